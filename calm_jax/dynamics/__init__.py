"""Robot dynamics as one pluggable piece: the :class:`Dynamics` protocol and the registry of
implementations by config name (``dynamics.name``).

A new robot is a new module here implementing :class:`Dynamics` plus an entry in
:data:`DYNAMICS` (and ``conf/dynamics/<name>.yaml``). Rollout, barrier, Lipschitz tables and
the nominal controller reach the robot only through this protocol.
"""

from __future__ import annotations

from calm_jax.dynamics.base import Dynamics
from calm_jax.dynamics.single_integrator import SingleIntegrator

DYNAMICS: dict[str, type[Dynamics]] = {"single_integrator": SingleIntegrator}
"""Config name -> implementation (instantiated without arguments)."""


SINGLE_INTEGRATOR = SingleIntegrator()
"""The default dynamics (the paper's robot)."""


def make_dynamics(name: str) -> Dynamics:
    """The dynamics a config names (``dynamics.name``)."""
    return DYNAMICS[name]()


__all__ = ["DYNAMICS", "SINGLE_INTEGRATOR", "Dynamics", "SingleIntegrator", "make_dynamics"]
