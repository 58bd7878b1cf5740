"""One control step of one run: perceive -> nominal -> safety layer (margin, filter) ->
integrate -> supervise, on the simulation state (:class:`SimState`), returning a typed
:class:`Transition` from which the running statistics (:mod:`calm_jax.sim.run_stats`) and the
per-step records are read."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.core.math import safe_norm
from calm_jax.model import supervisor as sup
from calm_jax.model.barrier import clearances
from calm_jax.model.lipschitz import LipschitzTables
from calm_jax.model.nominal import LOOKAHEAD
from calm_jax.model.perception import estimate
from calm_jax.sim.layer import LayerInfo, LayerParams, SafetyLayer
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
    """What the controller did at one step at the true state x: x_hat (n,) the estimate;
    sigma_true () the noise level at x; u (m,) the filtered input; info the safety layer's
    :class:`~calm_jax.sim.layer.LayerInfo` (nominal input, eps, beta, v_max, level, margin,
    feasibility, the Lipschitz constants used, ...)."""

    x_hat: jax.Array
    sigma_true: jax.Array
    u: jax.Array
    info: LayerInfo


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


def perceive(key, x, world: World, p: RunParams, st: Static) -> tuple[jax.Array, jax.Array]:
    """The estimate of true state x: the beacon-perceived position (eq. 20) and the robot's
    other sensors; -> (x_hat (n,), sigma(x) ())."""
    dyn = st.dynamics
    # (each part under a named scope: calm-jax-bench --profile charges its kernels to it)
    with jax.named_scope("perception"):
        p_hat, sigma_true = estimate(key, dyn.position(x), world, p.perception)
        return dyn.estimate(jax.random.fold_in(key, 1), x, p_hat), sigma_true


def filtered(x, x_hat, sigma_true, u_nom, state: sup.SupervisorState, world: World,
             tables: LipschitzTables, p: RunParams, st: Static) -> Control:
    """Nominal input u_nom (m,) through the safety layer at estimate x_hat of true state x."""
    u, info = SafetyLayer(st).filter(state, x_hat, u_nom, LayerParams(world, tables, p))
    return Control(x_hat=x_hat, sigma_true=sigma_true, u=u, info=info)


def advance(s: SimState, ctl: Control, world: World, p: RunParams, st: Static
            ) -> tuple[SimState, Transition]:
    """Apply the control's input from state s: integrate, advance the supervisor, and read the
    outcome (true clearances, progress, goal, deadlock); -> (next state, transition). A done
    run, or a step past the horizon, leaves the state as it is."""
    dyn = st.dynamics
    t, u = s.t, ctl.u
    with jax.named_scope("dynamics"):
        x_new = dyn.integrate(s.x, u, st.dt)
        finite = (jnp.all(jnp.isfinite(x_new)) & jnp.all(jnp.isfinite(ctl.info.u_nom))
                  & ctl.info.rows_finite)
    in_horizon = t < p.n_steps  # steps past the run's horizon (loop blocks, longer scans): inert
    alive = ~s.done & in_horizon
    x_new = jnp.where(alive & finite, x_new, s.x)

    new_sup, switched = SafetyLayer(st).supervise(s.sup, ctl.x_hat, u, ctl.info,
                                                  LayerParams(world, None, p))
    new_sup = tree.where(alive, new_sup, s.sup)
    switched = switched & alive

    with jax.named_scope("outcome"):  # true clearances, progress, goal and deadlock
        h_all = clearances(x_new, world, dyn)
        s_true = route_progress(dyn.position(x_new), world.route)
        improved = s_true > s.s_best + st.deadlock_progress
        s_best = jnp.where(alive & improved, s_true, s.s_best)
        t_best = jnp.where(alive & improved, t + 1, s.t_best)
        reached = safe_norm(dyn.tracking_point(x_new) - world.goal) < st.goal_tolerance
        deadlocked = (t + 1 - t_best) > st.deadlock_steps
    new = SimState(t=t + 1, x=x_new, sup=new_sup, done=s.done | reached | deadlocked | ~finite,
                   s_best=s_best, t_best=t_best)
    return new, Transition(before=s, control=ctl, alive=alive, in_horizon=in_horizon,
                           finite=finite, x_new=x_new, h=h_all, s_true=s_true, reached=reached,
                           deadlocked=deadlocked, switched=switched)


def step(s: SimState, key, world: World, tables: LipschitzTables, p: RunParams,
         st: Static) -> tuple[SimState, Transition]:
    """One control step of one run with the built-in nominal controller: perceive with
    ``fold_in(key, t)``, the nominal input at the level's speed cap, the safety layer, then
    :func:`advance`; -> (next state, transition)."""
    x_hat, sigma_true = perceive(jax.random.fold_in(key, s.t), s.x, world, p, st)
    with jax.named_scope("nominal"):
        u_nom = SafetyLayer(st).nominal(s.sup, x_hat, LayerParams(world, tables, p))
    return advance(s, filtered(s.x, x_hat, sigma_true, u_nom, s.sup, world, tables, p, st),
                   world, p, st)
