"""One control step of one run: perceive -> nominal -> margin -> filter -> integrate ->
supervise, on the simulation state (:class:`SimState`), returning a typed
:class:`Transition` from which the running statistics (:mod:`calm_jax.sim.run_stats`) and the
per-step records are read."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.core.constants import R0, R2
from calm_jax.core.math import safe_norm, value_at_min
from calm_jax.model import supervisor as sup
from calm_jax.model.barrier import barrier_terms, clearances
from calm_jax.model.filter.qp import safety_filter
from calm_jax.model.lipschitz import LipschitzTables, envelope
from calm_jax.model.margin import (
    constraint_rows,
    margin_coefficients,
    robust_barrier,
    safety_margin,
)
from calm_jax.model.nominal import LOOKAHEAD, nominal_control
from calm_jax.model.perception import eps_hat, estimate
from calm_jax.sim.params import RunParams, Static
from calm_jax.worlds.route import route_point, route_progress
from calm_jax.worlds.world import World


@tree.pytree_dataclass
class SimState:
    """What the dynamics and the supervisor carry from step to step. t () int32 steps; x (n,)
    true state; sup the supervisor's state; done () bool (reached, deadlocked or non-finite:
    the state is frozen); s_best () the best route progress so far [m] and t_best () int32 the
    step it was reached (the deadlock detector)."""

    t: jax.Array
    x: jax.Array
    sup: sup.SupervisorState
    done: jax.Array
    s_best: jax.Array
    t_best: jax.Array


@tree.pytree_dataclass
class Control:
    """What the controller computed at one step from the estimate (all at the true state x):
    x_hat (n,) estimate; sigma_true () noise level at x; sigma_star () worst case over the
    confidence ball; eps () error radius used; beta (), v_max (), level () int32 the percentile,
    speed cap and supervisor level used; u, u_nom (m,) filtered and nominal inputs; feasible,
    active () bool; h_hat () the supervisor's robust clearance (min_k h_k - a_k / gamma);
    margin () the binding row's MR-CBF margin; rows_finite () bool; env (K, 3) the Lipschitz
    constants used; covered () bool the active window covered the box (always for R0/R1)."""

    x_hat: jax.Array
    sigma_true: jax.Array
    sigma_star: jax.Array
    eps: jax.Array
    beta: jax.Array
    v_max: jax.Array
    level: jax.Array
    u: jax.Array
    u_nom: jax.Array
    feasible: jax.Array
    active: jax.Array
    h_hat: jax.Array
    margin: jax.Array
    rows_finite: jax.Array
    env: jax.Array
    covered: jax.Array


@tree.pytree_dataclass
class Transition:
    """One step's outcome: the state before (``before``) and the control applied, whether the
    run was ``alive`` (not done, in the horizon) and ``in_horizon``; ``finite`` () bool the new
    state, nominal input and rows are finite; x_new (n,) the state after (== before.x unless
    alive and finite); h (K,) true barriers at x_new; s_true () its route progress; reached,
    deadlocked, switched () bool."""

    before: SimState
    control: Control
    alive: jax.Array
    in_horizon: jax.Array
    finite: jax.Array
    x_new: jax.Array
    h: jax.Array
    s_true: jax.Array
    reached: jax.Array
    deadlocked: jax.Array
    switched: jax.Array


def init_state(world: World, p: RunParams, st: Static, done) -> SimState:
    """The state at rest at the world's start, facing along the route, top supervisor level;
    ``done`` () bool starts it frozen (a run whose parameters are not finite)."""
    dt = world.start.dtype
    i0 = jnp.zeros((), jnp.int32)
    toward = route_point(jnp.asarray(LOOKAHEAD, dt), world.route) - world.start
    x0 = st.dynamics.initial_state(world.start, jnp.arctan2(toward[1], toward[0]))
    return SimState(t=i0, x=x0,
                    sup=sup.init_state(p.supervisor, dt), done=done,
                    s_best=jnp.zeros((), dt), t_best=i0)


def control(key, x, level, world: World, tables: LipschitzTables, p: RunParams,
            st: Static) -> Control:
    """Perceive, plan, build the margin and filter at true state x.

    ``world`` is this run's world; ``tables`` are stacked over worlds."""
    dyn = st.dynamics
    perc = p.perception
    # (each part under a named scope: calm-jax-bench --profile charges its kernels to it)
    with jax.named_scope("perception"):
        p_hat, sigma_true = estimate(key, dyn.position(x), world, perc)
        x_hat = dyn.estimate(jax.random.fold_in(key, 1), x, p_hat)
        e_hat = eps_hat(p_hat, world, perc)
    is_r2 = p.variant == R2
    bounds = tuple(e * p.eps_scale for e in dyn.error_bounds(
        jnp.where(p.variant == R0, perc.eps_max, e_hat)))
    eps = bounds[0]  # the position's
    top = p.supervisor.betas.shape[-1] - 1
    level = jnp.where(is_r2, level, top)
    beta = jnp.where(is_r2, p.supervisor.betas[level], 100.0)
    v_max = p.supervisor.v_maxs[level]
    with jax.named_scope("envelope"):
        env, covered = envelope(tables, p.world_index, p_hat,
                                eps + 2 * st.dt * dyn.position_rate(v_max), beta, st.window)
        L = jnp.where(is_r2, env, tables.global_L[p.world_index])
    with jax.named_scope("barrier"):
        h, lfh, lgh = barrier_terms(x_hat, world, dyn)
        a, b = margin_coefficients(L, bounds, p.gamma)
        G, c = constraint_rows(h, lfh, lgh, a, p.gamma)
    with jax.named_scope("nominal"):
        u_nom = nominal_control(x_hat, world.route, v_max, p.gain, dyn)
    with jax.named_scope("filter"):
        res = safety_filter(u_nom, G, c, dyn.input_box(v_max), b,
                            mask=world.obstacle_mask, working_set=st.working_set)
    with jax.named_scope("barrier"):
        h_hat = jnp.min(robust_barrier(h, a, p.gamma))
        margin = value_at_min(h, safety_margin(a, b, res.u))
        rows_finite = (jnp.all(jnp.isfinite(G)) & jnp.all(jnp.isfinite(c))
                       & jnp.all(jnp.isfinite(b)))
    return Control(
        x_hat=x_hat, sigma_true=sigma_true, sigma_star=e_hat / perc.confidence, eps=eps,
        beta=beta, v_max=v_max, level=level, u=res.u, u_nom=u_nom, feasible=res.feasible,
        active=res.active, h_hat=h_hat, margin=margin, rows_finite=rows_finite,
        env=L, covered=(covered | ~is_r2) & dyn.in_box(x) & dyn.in_box(x_hat))


def step(s: SimState, key, world: World, tables: LipschitzTables, p: RunParams,
         st: Static) -> tuple[SimState, Transition]:
    """One control step of one run; -> (next state, transition)."""
    dyn = st.dynamics
    t = s.t
    ctl = control(jax.random.fold_in(key, t), s.x, s.sup.level, world, tables, p, st)
    u = ctl.u
    with jax.named_scope("dynamics"):
        x_new = dyn.integrate(s.x, u, st.dt)
        finite = (jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(ctl.u_nom))
                  & ctl.rows_finite)
    in_horizon = t < st.n_steps  # steps past the horizon (early-exit blocks) are inert
    alive = ~s.done & in_horizon
    x_new = jnp.where(alive & finite, x_new, s.x)

    with jax.named_scope("supervisor"):
        p_hat = dyn.position(ctl.x_hat)
        s_hat = route_progress(p_hat, world.route)
        # odometry: the commanded step from the estimate, along the route
        d_prog = (route_progress(dyn.position(dyn.integrate(ctl.x_hat, u, st.dt)), world.route)
                  - s_hat)
        new_sup, switched = sup.step(s.sup, p.supervisor,
                                     sup.next_progress(s.sup, p.supervisor, d_prog, s_hat),
                                     ctl.h_hat, st.dt)
    supervised = alive & (p.variant == R2)  # R0 and R1 keep the top level
    new_sup = tree.where(supervised, new_sup, s.sup)
    switched = switched & supervised

    with jax.named_scope("outcome"):  # true clearances, progress, goal and deadlock
        h_all = clearances(x_new, world, dyn)
        s_true = route_progress(dyn.position(x_new), world.route)
        improved = s_true > s.s_best + st.deadlock_progress
        s_best = jnp.where(alive & improved, s_true, s.s_best)
        t_best = jnp.where(alive & improved, t + 1, s.t_best)
        reached = safe_norm(dyn.barrier_point(x_new) - world.goal) < st.goal_tolerance
        deadlocked = (t + 1 - t_best) > st.deadlock_steps
    new = SimState(t=t + 1, x=x_new, sup=new_sup, done=s.done | reached | deadlocked | ~finite,
                   s_best=s_best, t_best=t_best)
    return new, Transition(before=s, control=ctl, alive=alive, in_horizon=in_horizon,
                           finite=finite, x_new=x_new, h=h_all, s_true=s_true, reached=reached,
                           deadlocked=deadlocked, switched=switched)
