"""Risk-aware percentile supervisor (Definition 3) as a pure step function.

Levels i = 0..L-1 (the paper's 1..L) with non-decreasing (beta_i, v_max_i). The progress metric
Pi_T is the route progress over the last T steps, read from a fixed-size ring buffer of the
cumulative progress so that T (and T_hold) are data: a sweep over them never recompiles.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

T_MAX = 128
"""Ring-buffer length: the largest progress window T (steps) a run may use."""


@dataclasses.dataclass(frozen=True)
class SupervisorParams:
    """Definition 3 parameters. betas, v_maxs (L,); window T and hold T_hold in steps;
    thresholds eta_rel < eta_up [m of progress over T steps], h_rel < h_up [m]."""

    betas: jax.Array
    v_maxs: jax.Array
    window: jax.Array
    hold: jax.Array
    eta_rel: jax.Array
    eta_up: jax.Array
    h_rel: jax.Array
    h_up: jax.Array


@dataclasses.dataclass(frozen=True)
class SupervisorState:
    """level () int32 (0-based), tau () int32 steps elapsed since the last switch (tau(t) of
    Definition 3 is tau + 1 at the next check), t () int32 steps,
    progress () cumulative route progress [m], history (T_MAX,) past cumulative progress."""

    level: jax.Array
    tau: jax.Array
    t: jax.Array
    progress: jax.Array
    history: jax.Array


for _cls in (SupervisorParams, SupervisorState):
    jax.tree_util.register_dataclass(
        _cls, data_fields=[f.name for f in dataclasses.fields(_cls)], meta_fields=[])


def init_state(sp: SupervisorParams, dtype=jnp.float32) -> SupervisorState:
    """Start at the top (most conservative) level with a full hold elapsed."""
    n_levels = sp.betas.shape[-1]
    return SupervisorState(
        level=jnp.asarray(n_levels - 1, jnp.int32), tau=jnp.asarray(sp.hold, jnp.int32),
        t=jnp.asarray(0, jnp.int32), progress=jnp.zeros((), dtype),
        history=jnp.zeros((T_MAX,), dtype))


def progress_window(state: SupervisorState, window) -> jax.Array:
    """Pi_T: progress over the last min(T, t) steps [m]; -> ()."""
    lag = jnp.minimum(window, state.t)
    past = state.history[jnp.mod(state.t - lag, T_MAX)]
    return state.progress - past


def step(state: SupervisorState, sp: SupervisorParams, delta_progress, h_hat_min):
    """Record this step's progress, then apply Definition 3; -> (new state, switched ())."""
    hist = state.history.at[jnp.mod(state.t, T_MAX)].set(state.progress)
    state = dataclasses.replace(state, history=hist, progress=state.progress + delta_progress,
                                t=state.t + 1)
    pi_t = progress_window(state, sp.window)
    elapsed = state.tau + 1  # steps since the last switch, this one included
    ready = elapsed >= sp.hold
    relax = (pi_t < sp.eta_rel) & (h_hat_min < sp.h_rel) & ready
    up = (pi_t > sp.eta_up) & (h_hat_min > sp.h_up) & ready
    n_levels = sp.betas.shape[-1]
    new_level = jnp.where(relax, jnp.maximum(0, state.level - 1),
                          jnp.where(up, jnp.minimum(n_levels - 1, state.level + 1), state.level))
    switched = new_level != state.level
    tau = jnp.where(switched, 0, elapsed)
    return dataclasses.replace(state, level=new_level.astype(jnp.int32),
                               tau=tau.astype(jnp.int32)), switched
