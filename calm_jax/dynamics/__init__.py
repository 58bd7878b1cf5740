"""Robot dynamics as one pluggable piece: the :class:`Dynamics` protocol and the registry of
implementations by config name (``dynamics.name``).

A new robot is a new module here implementing :class:`Dynamics` plus an entry in
:data:`DYNAMICS` (and ``conf/dynamics/<name>.yaml``; its parameters are the dataclass fields,
set from the same-named ``dynamics.*`` config fields). Rollout, barrier, Lipschitz tables and
the nominal controller reach the robot only through this protocol.
"""

from __future__ import annotations

import dataclasses

from calm_jax.dynamics.base import Dynamics
from calm_jax.dynamics.double_integrator import DoubleIntegrator
from calm_jax.dynamics.single_integrator import SingleIntegrator
from calm_jax.dynamics.unicycle import Unicycle

DYNAMICS: dict[str, type[Dynamics]] = {"single_integrator": SingleIntegrator,
                                       "unicycle": Unicycle,
                                       "double_integrator": DoubleIntegrator}
"""Config name -> implementation."""

SINGLE_INTEGRATOR = SingleIntegrator()
"""The default dynamics (the paper's robot)."""


def parameters(name: str) -> tuple[str, ...]:
    """The config fields (``dynamics.<field>``) the dynamics ``name`` takes."""
    return tuple(f.name for f in dataclasses.fields(DYNAMICS[name])
                 if f.name not in ("state_dim", "input_dim", "error_blocks", "barrier_offset"))


def make_dynamics(conf) -> Dynamics:
    """The dynamics a config section names (``dynamics.name`` and its parameters), from a
    :class:`calm_jax.config.schema.DynamicsConf` or a bare name."""
    if isinstance(conf, str):
        return DYNAMICS[conf]()
    values = {k: getattr(conf, k) for k in parameters(conf.name)}
    return DYNAMICS[conf.name](**{k: v if isinstance(v, str) else float(v)
                                  for k, v in values.items() if v is not None})


__all__ = ["DYNAMICS", "SINGLE_INTEGRATOR", "DoubleIntegrator", "Dynamics", "SingleIntegrator",
           "Unicycle", "make_dynamics", "parameters"]
