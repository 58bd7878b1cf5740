"""Running statistics of a run (what the metrics reduce), updated from each step's
:class:`calm_jax.sim.step.Transition`, and the per-run metrics (docs/design.md, 'Metrics') and
certificate they give at the end. Adding a metric: a field here, its update in :func:`update`
and its value in :func:`metrics`."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.core.math import safe_norm
from calm_jax.model import status
from calm_jax.model.barrier import clearances
from calm_jax.model.certificate import failed_bits
from calm_jax.model.clearance import (
    closest_pair,
    closest_pair_opening,
    effective_clearance,
    min_opening,
)
from calm_jax.sim.params import RunParams, Static
from calm_jax.sim.step import SimState, Transition
from calm_jax.worlds.route import route_length, route_progress
from calm_jax.worlds.world import World

SOFT_MIN_TAU = 0.05
"""Temperature [m] of the soft-min over barriers used by the differentiable surrogates."""


@tree.pytree_dataclass
class RunStats:
    """Accumulated over the steps a run was alive. status () int32 bits (:mod:`.status`);
    stuck (n,) where a deadlock was declared; n_steps, n_active, n_infeasible, n_p1 (P1
    violations), n_switches () int32 counts; min_true_h () [m]; sum_intervention, sum_beta,
    sum_margin () sums; min_traversed () narrowest opening passed [m]; t_goal () [s];
    soft_time, soft_violation () the differentiable surrogates' integrals (:mod:`.diff`)."""

    status: jax.Array
    stuck: jax.Array
    n_steps: jax.Array
    min_true_h: jax.Array
    n_active: jax.Array
    sum_intervention: jax.Array
    n_infeasible: jax.Array
    n_p1: jax.Array
    n_switches: jax.Array
    sum_beta: jax.Array
    min_traversed: jax.Array
    t_goal: jax.Array
    sum_margin: jax.Array
    soft_time: jax.Array
    soft_violation: jax.Array


def soft_min(h, tau=SOFT_MIN_TAU):
    """Smooth lower bound of min(h): -tau log sum exp(-h / tau) <= min(h); (K,) -> ()."""
    return -tau * jax.nn.logsumexp(-h / tau)


def soft_time_rate(s, world: World):
    """Integrand of the time-to-goal surrogate: the remaining route fraction 1 - s / L."""
    return 1.0 - s / route_length(world.route)


def soft_violation_rate(h):
    """Integrand of the violation surrogate: relu(-softmin_k h_k)^2 of the true state."""
    return jax.nn.relu(-soft_min(h)) ** 2


def _int(flag):
    return flag.astype(jnp.int32)


def init_stats(x0, params_ok) -> RunStats:
    """Nothing accumulated yet; a run whose parameters are not finite (``params_ok`` False)
    starts flagged nonfinite."""
    dt = x0.dtype
    z = jnp.zeros((), dt)
    i0 = jnp.zeros((), jnp.int32)
    return RunStats(
        status=jnp.where(params_ok, 0, status.NONFINITE).astype(jnp.int32), stuck=x0, n_steps=i0,
        min_true_h=jnp.asarray(jnp.inf, dt), n_active=i0, sum_intervention=z, n_infeasible=i0,
        n_p1=i0, n_switches=i0, sum_beta=z, min_traversed=jnp.asarray(jnp.inf, dt), t_goal=z,
        sum_margin=z, soft_time=z, soft_violation=z)


def update(r: RunStats, tr: Transition, world: World, st: Static) -> RunStats:
    """The statistics after one step."""
    dyn = st.dynamics
    ctl, alive = tr.control, tr.alive
    t = tr.before.t
    h_true = jnp.min(tr.h)
    w_here, between = closest_pair_opening(dyn.position(tr.x_new), world, tr.h)
    bits = r.status | jnp.where(
        alive,
        _int(tr.reached) * status.REACHED | _int(tr.deadlocked & ~tr.reached) * status.DEADLOCK
        | _int(h_true < 0) * status.COLLIDED | _int(~ctl.info.feasible) * status.INFEASIBLE
        | _int(~tr.finite) * status.NONFINITE | _int(~ctl.info.covered) * status.UNCOVERED
        | _int(ctl.info.beta < 100.0) * status.PERCENTILE, 0)
    x = tr.before.x
    dist = safe_norm(dyn.position(x) - dyn.position(ctl.x_hat))  # (other sensors: bounded
    # by construction, calm_jax.dynamics.noise.bounded_noise)
    # P1 up to the rounding of the positions themselves (an error truncated exactly at eps
    # must not count as a violation in float32)
    p1_tol = 8 * jnp.finfo(dist.dtype).eps * (1.0 + jnp.max(jnp.abs(x)))
    n_alive = _int(alive)
    return RunStats(
        status=bits,
        stuck=jnp.where(alive & tr.deadlocked & ~tr.reached, tr.x_new, r.stuck),
        n_steps=r.n_steps + n_alive,
        min_true_h=jnp.where(alive, jnp.minimum(r.min_true_h, h_true), r.min_true_h),
        n_active=r.n_active + n_alive * _int(ctl.info.active),
        sum_intervention=r.sum_intervention
        + jnp.where(alive & ctl.info.active, safe_norm(ctl.u - ctl.info.u_nom), 0.0),
        n_infeasible=r.n_infeasible + n_alive * _int(~ctl.info.feasible),
        n_p1=r.n_p1 + n_alive * _int(dist > ctl.info.eps + p1_tol),
        n_switches=r.n_switches + _int(tr.switched),
        sum_beta=r.sum_beta + jnp.where(alive, ctl.info.beta, 0.0),
        min_traversed=jnp.where(alive & between, jnp.minimum(r.min_traversed, w_here),
                                r.min_traversed),
        t_goal=jnp.where(alive & tr.reached, (t + 1) * st.dt, r.t_goal),
        sum_margin=r.sum_margin + jnp.where(alive, ctl.info.margin, 0.0),
        soft_time=r.soft_time
        + jnp.where(tr.in_horizon, soft_time_rate(tr.s_true, world), 0.0) * st.dt,
        soft_violation=r.soft_violation
        + jnp.where(tr.in_horizon, soft_violation_rate(tr.h), 0.0) * st.dt,
    )


def finish_frozen(r: RunStats, s: SimState, world: World, p: RunParams, st: Static
                  ) -> RunStats:
    """Add the surrogate increments of the steps a run stopped early would still have taken
    within its horizon (its state is frozen, so every remaining step adds the same)."""
    left = jnp.maximum(p.n_steps - s.t, 0) * st.dt
    h = clearances(s.x, world, st.dynamics)
    pos = st.dynamics.position(s.x)
    return r.replace(
        soft_time=r.soft_time + left * soft_time_rate(route_progress(pos, world.route), world),
        soft_violation=r.soft_violation + left * soft_violation_rate(h))


def certificate(r: RunStats, p: RunParams, st: Static) -> jax.Array:
    """The run's certificate bitmask (:mod:`calm_jax.model.certificate`; 0: the guarantee covers the
    run) from its statistics and parameters; -> () int32."""
    def clear(bit):
        return (r.status & bit) == 0

    return failed_bits(
        noise_truncated=p.perception.noise_trunc <= p.perception.confidence,
        eps_scale=p.eps_scale >= 1.0, p1=r.n_p1 == 0, lipschitz_certified=p.tables_certified,
        beta_100=clear(status.PERCENTILE), window_covered=clear(status.UNCOVERED),
        feasible=r.n_infeasible == 0, discrete_time=p.gamma * st.dt < 1.0,
        finite=clear(status.NONFINITE))


def metrics(r: RunStats, s: SimState, world: World, p: RunParams, st: Static) -> dict:
    """Per-run metrics (docs/design.md, 'Metrics') from the final statistics and state;
    array-valued."""
    dyn = st.dynamics
    reached = (r.status & status.REACHED) > 0
    h_all = clearances(s.x, world, dyn)
    i, j = closest_pair(h_all, world)
    at = dyn.position(jnp.where((r.status & status.DEADLOCK) > 0, r.stuck, s.x))
    w_stuck = min_opening(at, world.centers[i], world.radii[i], world.centers[j], world.radii[j])
    w = jnp.where(reached, r.min_traversed, w_stuck)
    n = jnp.maximum(r.n_steps, 1)
    bits = certificate(r, p, st)
    return dict(
        reached_goal=reached, collided=r.min_true_h < 0, min_true_h=r.min_true_h,
        c_eff=effective_clearance(w), cbf_active_frac=r.n_active / n,
        mean_intervention=r.sum_intervention / jnp.maximum(r.n_active, 1),
        t_goal=jnp.where(reached, r.t_goal, jnp.nan), n_switches=r.n_switches,
        mean_beta=r.sum_beta / n, infeasible_steps=r.n_infeasible,
        p1_violation_frac=r.n_p1 / n, mean_margin=r.sum_margin / n, status=r.status,
        deadlocked=(r.status & status.DEADLOCK) > 0, steps=r.n_steps,
        final_progress=route_progress(dyn.position(s.x), world.route)
        / route_length(world.route),
        soft_time=r.soft_time, soft_violation=r.soft_violation, certificate=bits,
        certified=bits == 0,
    )
