"""A functional environment in the gymnax style, with the CALM-CBF safety layer built in:

    state, obs = env.reset(key, params)
    state, obs, reward, done, info = env.step(key, state, action, params)

The action is the NOMINAL input (m,): the safety layer (:class:`~calm_jax.sim.layer.SafetyLayer`)
filters it, and ``info`` says what it did. The true state stays hidden in ``state``; the
observation is what the robot knows. Every function is pure and works on one environment:
``jax.vmap`` it over environments and ``jax.jit`` the loop.

Noise: the estimate observed after t steps is drawn with ``fold_in(key, t)`` of the key that
reset (t = 0) or the step that reached it was given. Passing one key ``k`` to every call gives
the noise of ``calm-jax``'s rollout for a run whose key is ``k``
(:func:`run_key`), so the built-in nominal controller as the policy reproduces the rollout bit
for bit.

Reward per step: the progress made along the planned route [m] (the route position of the true
state), minus ``collision_penalty`` on the step the true state first enters an obstacle
(h < 0) and ``deadlock_penalty`` on the step a deadlock is declared. ``done`` is true once the
run reached the goal, deadlocked, went non-finite, or used up the horizon; a done environment
stays frozen (no automatic reset: call :meth:`CalmEnv.reset`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.model.perception import eps_hat
from calm_jax.sim import run_stats
from calm_jax.sim.layer import LayerInfo, LayerParams, SafetyLayer
from calm_jax.sim.params import Static
from calm_jax.sim.rollout import params_finite
from calm_jax.sim.run_stats import RunStats
from calm_jax.sim.step import SimState, advance, filtered, init_state, perceive
from calm_jax.worlds.route import route_progress


def run_key(seed) -> jax.Array:
    """The key of ``calm-jax``'s run with this seed: ``fold_in(key(0), seed)``."""
    return jax.random.fold_in(jax.random.key(0), seed)


EnvParams = LayerParams
"""One environment's parameters: the safety layer's (world, tables, run parameters)."""


@tree.pytree_dataclass
class EnvState:
    """Hidden state: the simulation state (true state x inside), the running statistics of
    the run's metrics, and the estimate the last observation showed."""

    sim: SimState
    stats: RunStats
    x_hat: jax.Array
    sigma_true: jax.Array


@tree.pytree_dataclass
class Observation:
    """What the robot knows: x_hat (n,) the state estimate; eps () the error bound its
    perception reports for it [m] (eq. 19); v_max () the speed cap of the supervisor's level
    [m/s] (a policy should aim within it); t () int32 steps so far."""

    x_hat: jax.Array
    eps: jax.Array
    v_max: jax.Array
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class CalmEnv:
    """The environment of one static signature (:class:`~calm_jax.sim.params.Static`: the
    dynamics, time step, filter and deadlock settings); the horizon is the run's
    (``params.run.n_steps``): an episode is done there."""

    static: Static
    collision_penalty: float = 10.0
    deadlock_penalty: float = 10.0

    @property
    def layer(self) -> SafetyLayer:
        return SafetyLayer(self.static)

    def reset(self, key, params: EnvParams) -> tuple[EnvState, Observation]:
        """The run at rest at the world's start (top supervisor level) and its first
        observation, drawn with ``fold_in(key, 0)``. Non-finite parameters start it done."""
        ok = params_finite(params.run) & ~jnp.isnan(params.run.perception.noise_trunc)
        sim = init_state(params.world, params.run, self.static, done=~ok)
        x_hat, sigma = perceive(jax.random.fold_in(key, sim.t), sim.x, params.world,
                                params.run, self.static)
        state = EnvState(sim=sim, stats=run_stats.init_stats(sim.x, ok), x_hat=x_hat,
                         sigma_true=sigma)
        return state, self.observe(state, params)

    def observe(self, state: EnvState, params: EnvParams) -> Observation:
        """The observation of a state (no new noise: the estimate the state holds)."""
        dyn = self.static.dynamics
        lim = self.layer.limits(state.sim.sup, params)
        return Observation(
            x_hat=state.x_hat, eps=eps_hat(dyn.position(state.x_hat), params.world,
                                           params.run.perception),
            v_max=lim.v_max, t=state.sim.t)

    def step(self, key, state: EnvState, action, params: EnvParams, shield=True
             ) -> tuple[EnvState, Observation, jax.Array, jax.Array, dict]:
        """Filter the nominal ``action`` (m,) at the observed estimate, apply it, and observe
        again with ``fold_in(key, t + 1)``; -> (state, observation, reward (), done () bool,
        info: ``layer`` (:class:`LayerInfo`), ``u`` the applied input, ``h_true`` the true
        clearance after the step [m], ``reached``, ``deadlocked``, ``collided`` () bool).

        ``shield`` (() bool, may be traced: one program for both) False applies the action
        itself: the same run without the safety layer, for comparison (the layer still
        reports what it would have done, and the run's certificate does not apply)."""
        st, world, p = self.static, params.world, params.run
        s = state.sim
        ctl = filtered(s.x, state.x_hat, state.sigma_true, jnp.asarray(action, s.x.dtype),
                       s.sup, world, params.tables, p, st)
        ctl = ctl.replace(u=jnp.where(shield, ctl.u, ctl.info.u_nom))
        sim, tr = advance(s, ctl, world, p, st)
        stats = run_stats.update(state.stats, tr, world, st)
        x_hat, sigma = perceive(jax.random.fold_in(key, sim.t), sim.x, world, p, st)
        new = EnvState(sim=sim, stats=stats, x_hat=x_hat, sigma_true=sigma)
        h_true = jnp.min(tr.h)
        first_hit = tr.alive & (h_true < 0) & (state.stats.min_true_h >= 0)
        progress = jnp.where(tr.alive, tr.s_true - route_progress(
            st.dynamics.position(s.x), world.route), 0.0)
        reward = (progress - self.collision_penalty * first_hit
                  - self.deadlock_penalty * (tr.alive & tr.deadlocked & ~tr.reached))
        done = sim.done | (sim.t >= p.n_steps)
        info = {"layer": ctl.info, "u": ctl.u, "h_true": h_true, "reached": tr.reached,
                "deadlocked": tr.deadlocked, "collided": stats.min_true_h < 0}
        return new, self.observe(new, params), reward, done, info

    def metrics(self, state: EnvState, params: EnvParams) -> dict:
        """The run's metrics so far, as ``calm-jax`` computes them (metrics.json's keys)."""
        return run_stats.metrics(state.stats, state.sim, params.world, params.run, self.static)


__all__ = ["CalmEnv", "EnvParams", "EnvState", "LayerInfo", "Observation", "run_key"]
