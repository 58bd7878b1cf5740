"""One control step (perceive -> nominal -> margin -> filter -> integrate -> record), a
``lax.scan`` over the horizon and ``jit(vmap(...))`` over a batch of runs.

Everything a sweep varies (robot variant, noise, gamma, supervisor, seed, world index) is an
array leaf of :class:`RunParams`; only shapes and a few switches in :class:`Static` change the
compiled program. Worlds and their Lipschitz tables are stacked (W, ...) and each run picks its
own by ``world_index``, so runs in different worlds share one compiled call.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from calm_jax import supervisor as sup
from calm_jax._math import safe_norm, value_at_min
from calm_jax.barrier import barrier_terms
from calm_jax.certificate import failed_bits
from calm_jax.filter import safety_filter
from calm_jax.lipschitz import LipschitzTables, envelope
from calm_jax.margin import constraint_rows, margin_coefficients, robust_barrier, safety_margin
from calm_jax.metrics import closest_pair, closest_pair_opening, effective_clearance, min_opening
from calm_jax.perception import Perception, eps_hat, estimate
from calm_jax.planner import nominal_control, route_length, route_progress
from calm_jax.world import World

R0, R1, R2 = 0, 1, 2
EXIT_BLOCK = 50
"""Steps per block of the early-exit loop (a run stops at the first block end after done)."""
ROBOTS = {"r0": R0, "r1": R1, "r2": R2}

# status bits of a run (metrics "status")
STATUS_REACHED, STATUS_DEADLOCK, STATUS_COLLIDED = 1, 2, 4
STATUS_INFEASIBLE, STATUS_NONFINITE, STATUS_UNCOVERED = 8, 16, 32
STATUS_PERCENTILE = 64  # some step used Lipschitz constants below beta = 100


@dataclasses.dataclass(frozen=True)
class RunParams:
    """Per-run parameters (all array leaves; batch them with a leading axis).

    variant () int32: R0, R1 or R2. seed () int32: the run's key is fold_in(key(0), seed).
    world_index () int32 into the stacked worlds. gamma (): alpha(h) = gamma h. eps_scale ():
    multiplies the error radius (>= 1 keeps P1). gain (): nominal controller gain.
    tables_certified () bool: the world's constants and tables were built certified (only
    read by the run's certificate).
    """

    variant: jax.Array
    seed: jax.Array
    world_index: jax.Array
    gamma: jax.Array
    eps_scale: jax.Array
    gain: jax.Array
    perception: Perception
    supervisor: sup.SupervisorParams
    tables_certified: jax.Array


@dataclasses.dataclass(frozen=True)
class Static:
    """What changes the compiled program: horizon and sizes (hashable)."""

    n_steps: int = 3000
    dt: float = 0.02
    working_set: int = 4
    window: int = 4
    deadlock_steps: int = 250
    deadlock_progress: float = 0.25
    goal_tolerance: float = 0.25
    record: bool = False
    early_exit: bool = True  # stop once a run is done (a while loop: not reverse-differentiable)
    tile: int = 1024  # batches of several tiles run tile by tile (see batch_rollout)


jax.tree_util.register_dataclass(
    RunParams, data_fields=[f.name for f in dataclasses.fields(RunParams)], meta_fields=[])


class Carry(NamedTuple):
    t: jax.Array
    x: jax.Array
    sup: sup.SupervisorState
    done: jax.Array
    status: jax.Array
    s_best: jax.Array
    t_best: jax.Array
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


SOFT_MIN_TAU = 0.05
"""Temperature [m] of the soft-min over barriers used by the differentiable surrogates."""


def soft_min(h, tau=SOFT_MIN_TAU):
    """Smooth lower bound of min(h): -tau log sum exp(-h / tau) <= min(h); (K,) -> ()."""
    return -tau * jax.nn.logsumexp(-h / tau)


def _soft_time_rate(s, world: World):
    """Integrand of the time-to-goal surrogate: the remaining route fraction 1 - s / L."""
    return 1.0 - s / route_length(world.route)


def _soft_violation_rate(h):
    """Integrand of the violation surrogate: relu(-softmin_k h_k)^2 of the true state."""
    return jax.nn.relu(-soft_min(h)) ** 2


def _int(flag):
    return flag.astype(jnp.int32)


def _pick(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def params_finite(p: RunParams) -> jax.Array:
    """Whether every float leaf of the run's parameters is finite (noise_trunc may be inf)."""
    leaves = [x for path, x in jax.tree_util.tree_leaves_with_path(p)
              if jnp.issubdtype(x.dtype, jnp.floating)
              and not jax.tree_util.keystr(path).endswith("noise_trunc")]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def init_carry(world: World, p: RunParams) -> Carry:
    """Initial state; a run with non-finite parameters starts done, flagged nonfinite."""
    dt = world.start.dtype
    z = jnp.zeros((), dt)
    i0 = jnp.zeros((), jnp.int32)
    ok = params_finite(p) & ~jnp.isnan(p.perception.noise_trunc)
    return Carry(
        t=i0, x=world.start, sup=sup.init_state(p.supervisor, dt), done=~ok,
        status=jnp.where(ok, 0, STATUS_NONFINITE).astype(jnp.int32), s_best=z, t_best=i0,
        stuck=world.start, n_steps=i0,
        min_true_h=jnp.asarray(jnp.inf, dt), n_active=i0, sum_intervention=z, n_infeasible=i0,
        n_p1=i0, n_switches=i0, sum_beta=z, min_traversed=jnp.asarray(jnp.inf, dt), t_goal=z,
        sum_margin=z, soft_time=z, soft_violation=z)


def control(key, x, level, world: World, tables: LipschitzTables, p: RunParams, st: Static):
    """Perceive, plan, build the margin and filter at true state x; -> dict of this step.

    ``world`` is this run's world; ``tables`` are stacked over worlds."""
    perc = p.perception
    x_hat, sigma_true = estimate(key, x, world, perc)
    e_hat = eps_hat(x_hat, world, perc)
    is_r2 = p.variant == R2
    eps = jnp.where(p.variant == R0, perc.eps_max, e_hat) * p.eps_scale
    top = p.supervisor.betas.shape[-1] - 1
    level = jnp.where(is_r2, level, top)
    beta = jnp.where(is_r2, p.supervisor.betas[level], 100.0)
    v_max = p.supervisor.v_maxs[level]
    env, covered = envelope(tables, p.world_index, x_hat, eps + 2 * st.dt * v_max, beta,
                            st.window)
    L = jnp.where(is_r2, env, tables.global_L[p.world_index])
    h, lfh, lgh = barrier_terms(x_hat, world)
    a, b = margin_coefficients(L, eps, p.gamma)
    G, c = constraint_rows(h, lfh, lgh, a, p.gamma)
    u_nom = nominal_control(x_hat, world.route, v_max, p.gain)
    res = safety_filter(u_nom, G, c, v_max, b, mask=world.obstacle_mask,
                        working_set=st.working_set)
    h_hat = jnp.min(robust_barrier(h, a, p.gamma))
    margin = value_at_min(h, safety_margin(a, b, res.u))
    return dict(x_hat=x_hat, sigma_true=sigma_true, sigma_star=e_hat / perc.confidence,
                eps=eps, beta=beta, v_max=v_max, level=level, u=res.u, u_nom=u_nom,
                feasible=res.feasible, active=res.active, h_hat=h_hat, margin=margin,
                rows_finite=jnp.all(jnp.isfinite(G)) & jnp.all(jnp.isfinite(c))
                & jnp.all(jnp.isfinite(b)),
                env=L, covered=covered | ~is_r2)


def step(carry: Carry, key, world: World, tables: LipschitzTables, p: RunParams, st: Static):
    """One control step of one run; -> (carry, record or None)."""
    t = carry.t
    out = control(jax.random.fold_in(key, t), carry.x, carry.sup.level, world, tables, p, st)
    u = out["u"]
    x_new = carry.x + st.dt * u
    finite = (jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(out["u_nom"]))
              & out["rows_finite"])
    in_horizon = t < st.n_steps  # steps past the horizon (early-exit blocks) are inert
    alive = ~carry.done & in_horizon
    x_new = jnp.where(alive & finite, x_new, carry.x)

    s_hat = route_progress(out["x_hat"], world.route)
    d_prog = route_progress(out["x_hat"] + st.dt * u, world.route) - s_hat  # odometry
    new_sup, switched = sup.step(carry.sup, p.supervisor,
                                 sup.next_progress(carry.sup, p.supervisor, d_prog, s_hat),
                                 out["h_hat"], st.dt)
    supervised = alive & (p.variant == R2)  # R0 and R1 keep the top level
    new_sup = jax.tree.map(lambda n, o: jnp.where(supervised, n, o), new_sup, carry.sup)
    switched = switched & supervised

    h_all = barrier_terms(x_new, world)[0]
    h_true = jnp.min(h_all)
    w_here, between = closest_pair_opening(x_new, world, h_all)
    s_true = route_progress(x_new, world.route)
    improved = s_true > carry.s_best + st.deadlock_progress
    s_best = jnp.where(alive & improved, s_true, carry.s_best)
    t_best = jnp.where(alive & improved, t + 1, carry.t_best)
    reached = safe_norm(x_new - world.goal) < st.goal_tolerance
    deadlocked = (t + 1 - t_best) > st.deadlock_steps
    status = carry.status | jnp.where(
        alive,
        _int(reached) * STATUS_REACHED | _int(deadlocked & ~reached) * STATUS_DEADLOCK
        | _int(h_true < 0) * STATUS_COLLIDED | _int(~out["feasible"]) * STATUS_INFEASIBLE
        | _int(~finite) * STATUS_NONFINITE | _int(~out["covered"]) * STATUS_UNCOVERED
        | _int(out["beta"] < 100.0) * STATUS_PERCENTILE, 0)
    done = carry.done | reached | deadlocked | ~finite
    dist = safe_norm(carry.x - out["x_hat"])
    # P1 up to the rounding of the positions themselves (an error truncated exactly at eps
    # must not count as a violation in float32)
    p1_tol = 8 * jnp.finfo(dist.dtype).eps * (1.0 + jnp.max(jnp.abs(carry.x)))
    n_alive = _int(alive)
    new = Carry(
        t=t + 1, x=x_new, sup=new_sup, done=done, status=status, s_best=s_best, t_best=t_best,
        stuck=jnp.where(alive & deadlocked & ~reached, x_new, carry.stuck),
        n_steps=carry.n_steps + n_alive,
        min_true_h=jnp.where(alive, jnp.minimum(carry.min_true_h, h_true), carry.min_true_h),
        n_active=carry.n_active + n_alive * _int(out["active"]),
        sum_intervention=carry.sum_intervention
        + jnp.where(alive & out["active"], safe_norm(u - out["u_nom"]), 0.0),
        n_infeasible=carry.n_infeasible + n_alive * _int(~out["feasible"]),
        n_p1=carry.n_p1 + n_alive * _int(dist > out["eps"] + p1_tol),
        n_switches=carry.n_switches + _int(switched),
        sum_beta=carry.sum_beta + jnp.where(alive, out["beta"], 0.0),
        min_traversed=jnp.where(alive & between, jnp.minimum(carry.min_traversed, w_here),
                                carry.min_traversed),
        t_goal=jnp.where(alive & reached, (t + 1) * st.dt, carry.t_goal),
        sum_margin=carry.sum_margin + jnp.where(alive, out["margin"], 0.0),
        soft_time=carry.soft_time + jnp.where(in_horizon, _soft_time_rate(s_true, world), 0.0)
        * st.dt,
        soft_violation=carry.soft_violation
        + jnp.where(in_horizon, _soft_violation_rate(h_all), 0.0) * st.dt,
    )
    if not st.record:
        return new, None
    rec = dict(x=carry.x, h_true=h_true, alive=alive, **{
        k: out[k] for k in ("x_hat", "sigma_true", "sigma_star", "eps", "beta", "v_max",
                            "level", "u", "u_nom", "margin", "env", "active")})
    return new, rec


def rollout(worlds: World, tables: LipschitzTables, p: RunParams, st: Static):
    """Scan one run over the horizon; worlds/tables stacked (W, ...). -> (metrics, records)."""
    world = _pick(worlds, p.world_index)
    key = jax.random.fold_in(jax.random.key(0), p.seed)
    # checkpointed step: reverse mode keeps only the carry per step (no cost without AD)
    body = jax.checkpoint(lambda c: step(c, key, world, tables, p, st))
    init = init_carry(world, p)
    if st.record or not st.early_exit:
        carry, recs = jax.lax.scan(lambda c, _: body(c), init, None, length=st.n_steps)
        return summarize(carry, world, p, st), recs

    def block(c):
        return jax.lax.scan(lambda c, _: (body(c)[0], None), c, None, length=EXIT_BLOCK)[0]

    carry = jax.lax.while_loop(lambda c: (c.t < st.n_steps) & ~c.done, block, init)
    # A done run's state is frozen: its remaining steps add the same surrogate increments.
    left = jnp.maximum(st.n_steps - carry.t, 0) * st.dt
    h = barrier_terms(carry.x, world)[0]
    carry = carry._replace(
        soft_time=carry.soft_time + left * _soft_time_rate(route_progress(carry.x, world.route),
                                                           world),
        soft_violation=carry.soft_violation + left * _soft_violation_rate(h))
    return summarize(carry, world, p, st), None


def certificate(c: Carry, p: RunParams, st: Static) -> jax.Array:
    """The run's certificate bitmask (:mod:`calm_jax.certificate`; 0: the guarantee covers the
    run) from its final carry and parameters; -> () int32."""
    def clear(bit):
        return (c.status & bit) == 0

    return failed_bits(
        noise_truncated=p.perception.noise_trunc <= p.perception.confidence,
        eps_scale=p.eps_scale >= 1.0, p1=c.n_p1 == 0, lipschitz_certified=p.tables_certified,
        beta_100=clear(STATUS_PERCENTILE), window_covered=clear(STATUS_UNCOVERED),
        feasible=c.n_infeasible == 0, discrete_time=p.gamma * st.dt < 1.0,
        finite=clear(STATUS_NONFINITE))


def summarize(c: Carry, world: World, p: RunParams, st: Static) -> dict:
    """Per-run metrics (DESIGN §5 keys) from the final carry; array-valued."""
    reached = (c.status & STATUS_REACHED) > 0
    h_all = barrier_terms(c.x, world)[0]
    i, j = closest_pair(h_all, world)
    at = jnp.where((c.status & STATUS_DEADLOCK) > 0, c.stuck, c.x)
    w_stuck = min_opening(at, world.centers[i], world.radii[i], world.centers[j], world.radii[j])
    w = jnp.where(reached, c.min_traversed, w_stuck)
    n = jnp.maximum(c.n_steps, 1)
    bits = certificate(c, p, st)
    return dict(
        reached_goal=reached, collided=c.min_true_h < 0, min_true_h=c.min_true_h,
        c_eff=effective_clearance(w), cbf_active_frac=c.n_active / n,
        mean_intervention=c.sum_intervention / jnp.maximum(c.n_active, 1),
        t_goal=jnp.where(reached, c.t_goal, jnp.nan), n_switches=c.n_switches,
        mean_beta=c.sum_beta / n, infeasible_steps=c.n_infeasible,
        p1_violation_frac=c.n_p1 / n, mean_margin=c.sum_margin / n, status=c.status,
        deadlocked=(c.status & STATUS_DEADLOCK) > 0, steps=c.n_steps,
        final_progress=route_progress(c.x, world.route) / route_length(world.route),
        soft_time=c.soft_time, soft_violation=c.soft_violation, certificate=bits,
        certified=bits == 0,
    )


TRACES = {"batch_rollout": 0}
"""How often the batched rollout was traced (each trace is one compilation)."""


@functools.cache
def batch_rollout(st: Static):
    """jit(vmap(rollout)) over runs for one static signature (cached per Static); worlds and
    tables (stacked over worlds) are shared by the batch.

    A batch of ``k > 1`` whole tiles of ``st.tile`` runs is scanned tile by tile (each tile
    vmapped, and spread over the devices like the batch): its working set then stays in cache
    (untiled, batch 8192 ran up to 36 % slower per robot-step than 1024) and each tile stops as
    soon as its own runs are done. Tile j holds runs j, j + k, j + 2k, ... Results do not
    depend on the tiling."""

    def one(w, t, p):
        TRACES["batch_rollout"] += 1  # Python side effect: runs once per trace only
        return rollout(w, t, p, st)

    run = jax.vmap(one, in_axes=(None, None, 0))

    def batched(w, t, p):
        n = jax.tree.leaves(p)[0].shape[0]
        k = n // st.tile
        if k < 2 or n % st.tile:
            return run(w, t, p)
        tiles = jax.tree.map(lambda x: jnp.moveaxis(x.reshape((st.tile, k) + x.shape[1:]), 1, 0),
                             p)
        out = jax.lax.map(lambda q: run(w, t, q), tiles)
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1).reshape((n,) + x.shape[2:]), out)

    return jax.jit(batched)
