"""What a run is given: :class:`RunParams` (array leaves, batched and swept as data) and
:class:`Static` (the compiled program's signature). :mod:`calm_jax.config.lower` builds both from
a validated config.
"""

from __future__ import annotations

import dataclasses

import jax

from calm_jax.core.tree import pytree_dataclass
from calm_jax.dynamics import SINGLE_INTEGRATOR, Dynamics
from calm_jax.model.perception import Perception
from calm_jax.model.supervisor import SupervisorParams


@pytree_dataclass
class RunParams:
    """Per-run parameters (all array leaves; batch them with a leading axis).

    variant () int32: R0, R1 or R2 (:data:`calm_jax.core.constants.ROBOT_NAMES`). seed () int32: the
    run's key is fold_in(key(0), seed). world_index () int32 into the stacked worlds. n_steps ()
    int32: the run's horizon in steps (steps from it on are inert). gamma ():
    alpha(h) = gamma h. eps_scale (): multiplies the error radius (>= 1 keeps P1). gain ():
    nominal controller gain. tables_certified () bool: the world's constants and tables were
    built certified (only read by the run's certificate).
    """

    variant: jax.Array
    seed: jax.Array
    world_index: jax.Array
    n_steps: jax.Array
    gamma: jax.Array
    eps_scale: jax.Array
    gain: jax.Array
    perception: Perception
    supervisor: SupervisorParams
    tables_certified: jax.Array


@dataclasses.dataclass(frozen=True)
class Static:
    """What changes the compiled program: the dynamics, the loop, sizes and thresholds
    (hashable).

    ``n_steps`` None: the early-exit loop, which runs until every run is done or past its own
    horizon (``RunParams.n_steps``: runs of any horizons share one program). An int: a
    fixed-length ``lax.scan`` of that many steps, what per-step records (``record``) and
    reverse-mode differentiation need; it must cover every run's horizon."""

    n_steps: int | None = None
    dt: float = 0.02
    working_set: int = 4
    window: int = 4
    deadlock_steps: int = 250
    deadlock_progress: float = 0.25
    goal_tolerance: float = 0.25
    record: bool = False  # per-step records (B, n_steps, ...): needs the scan
    tile: int = 1024  # batches of several tiles run tile by tile (see batch_rollout)
    dynamics: Dynamics = SINGLE_INTEGRATOR

    def __post_init__(self):
        if self.record and self.n_steps is None:
            raise ValueError("Static.record = True needs the fixed-length scan: set n_steps "
                             "(the early-exit loop keeps no per-step records)")
