"""Risk-aware percentile supervisor (Definition 3) as a pure step function.

Levels i = 0..L-1 (the paper's 1..L) with non-decreasing (beta_i, v_max_i). The progress metric
Pi_T (Definition 3 leaves it open: "a scalar progress metric computed over a sliding time window
of length T") is read from a cumulative route-progress signal p_t kept in a fixed-size ring
buffer, so that T (and T_hold) are data: a sweep over them never recompiles. Which signal and
which reading are data too (:data:`SOURCES`, :data:`READINGS`):

* source ``odometry``: p_t integrates the commanded step along the route at x_hat (noise-free);
  ``estimate``: p_t = s(x_hat_t), the route position of the raw estimate; ``filtered``: an
  exponential filter of s(x_hat_t), p_t = p_{t-1} + a (s(x_hat_t) - p_{t-1}), a = smoothing;
* reading ``distance``: Pi_T = p_t - p_{t-T} [m]; ``rate``: the same over the window's
  duration, Pi_T = (p_t - p_{t-T}) / (T dt) [m/s]. The thresholds eta are in the reading's unit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core.tree import pytree_dataclass

T_MAX = 128
"""Ring-buffer length: the largest progress window T (steps) a run may use."""
SOURCES = ("odometry", "estimate", "filtered")
"""Progress signals (index = ``SupervisorParams.source``)."""
READINGS = ("distance", "rate")
"""Readings of Pi_T over the window (index = ``SupervisorParams.reading``)."""


@pytree_dataclass
class SupervisorParams:
    """Definition 3 parameters. betas, v_maxs (L,); window T and hold T_hold in steps;
    thresholds eta_rel < eta_up [the reading's unit: m over T steps, or m/s], h_rel < h_up
    [m]; source () int32 into SOURCES, reading () int32 into READINGS, smoothing () the
    filtered source's weight a in (0, 1]."""

    betas: jax.Array
    v_maxs: jax.Array
    window: jax.Array
    hold: jax.Array
    eta_rel: jax.Array
    eta_up: jax.Array
    h_rel: jax.Array
    h_up: jax.Array
    source: jax.Array
    reading: jax.Array
    smoothing: jax.Array


@pytree_dataclass
class SupervisorState:
    """level () int32 (0-based), tau () int32 steps elapsed since the last switch (tau(t) of
    Definition 3 is tau + 1 at the next check), t () int32 steps,
    progress () cumulative route progress [m], history (T_MAX,) past cumulative progress."""

    level: jax.Array
    tau: jax.Array
    t: jax.Array
    progress: jax.Array
    history: jax.Array


def init_state(sp: SupervisorParams, dtype=jnp.float32) -> SupervisorState:
    """Start at the top (most conservative) level with a full hold elapsed."""
    n_levels = sp.betas.shape[-1]
    return SupervisorState(
        level=jnp.asarray(n_levels - 1, jnp.int32), tau=jnp.asarray(sp.hold, jnp.int32),
        t=jnp.asarray(0, jnp.int32), progress=jnp.zeros((), dtype),
        history=jnp.zeros((T_MAX,), dtype))


def progress_window(state: SupervisorState, window) -> jax.Array:
    """Progress of the signal over the last min(T, t) steps [m]; -> ()."""
    lag = jnp.minimum(window, state.t)
    past = state.history[jnp.mod(state.t - lag, T_MAX)]
    return state.progress - past


def progress_metric(state: SupervisorState, sp: SupervisorParams, dt) -> jax.Array:
    """Pi_T in the reading's unit (m over the window, or m/s); -> ()."""
    lag = jnp.maximum(jnp.minimum(sp.window, state.t), 1)
    dist = progress_window(state, sp.window)
    return jnp.where(sp.reading == READINGS.index("rate"), dist / (lag * dt), dist)


def next_progress(state: SupervisorState, sp: SupervisorParams, odometry_step, s_hat):
    """The signal p_t of the source after this step: ``odometry_step`` is the commanded step
    along the route [m], ``s_hat`` the route position of this step's estimate [m]; -> ()."""
    return jnp.where(
        sp.source == SOURCES.index("odometry"), state.progress + odometry_step,
        jnp.where(sp.source == SOURCES.index("estimate"), s_hat,
                  state.progress + sp.smoothing * (s_hat - state.progress)))


def step(state: SupervisorState, sp: SupervisorParams, progress, h_hat_min, dt):
    """Record this step's progress signal ``progress`` (:func:`next_progress`), then apply
    Definition 3 with the time step ``dt``; -> (new state, switched ())."""
    hist = state.history.at[jnp.mod(state.t, T_MAX)].set(state.progress)
    state = state.replace(history=hist,
                                progress=jnp.asarray(progress, state.progress.dtype),
                                t=state.t + 1)
    pi_t = progress_metric(state, sp, dt)
    elapsed = state.tau + 1  # steps since the last switch, this one included
    ready = elapsed >= sp.hold
    relax = (pi_t < sp.eta_rel) & (h_hat_min < sp.h_rel) & ready
    up = (pi_t > sp.eta_up) & (h_hat_min > sp.h_up) & ready
    n_levels = sp.betas.shape[-1]
    new_level = jnp.where(relax, jnp.maximum(0, state.level - 1),
                          jnp.where(up, jnp.minimum(n_levels - 1, state.level + 1), state.level))
    switched = new_level != state.level
    tau = jnp.where(switched, 0, elapsed)
    return state.replace(level=new_level.astype(jnp.int32),
                               tau=tau.astype(jnp.int32)), switched
