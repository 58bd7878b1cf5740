"""The library's entry points: the safety layer under any nominal input, and the gymnax-style
environment. With the built-in nominal controller as its policy, the environment reproduces
``calm-jax``'s rollout bit for bit; under a random policy, no certified run collides. Two
compiles of the rollout and the environment's loop (one loop shape, N_ENVS environments, for
both policies), one of the layer alone: about 35 s on one core."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calm_jax
from calm_jax.config import schema
from calm_jax.model.filter.qp import constraint_slack
from calm_jax.run import engine, report

NEAR_GAP = {"world.start": [2.6, 0.3], "sim.horizon": 2.0, "robot.eps_scale": 1.2}
"""Next to the Gap world's first opening, where the filter acts within the horizon."""
N_ENVS = 256
"""Environments per loop call (the nominal policy's six runs are padded to it)."""
TRACES = {"loop": 0}


@functools.cache
def _loop(env, n_steps):
    """jit(vmap over environments of reset + n_steps steps) with a policy mixing the built-in
    nominal input (weight 1 - w) and a random action (weight w: a drift drawn per environment,
    in +-2 v_max per axis, plus a jitter in +-v_max drawn per step), with
    the safety layer on or off (``shield``, traced: one program for both). Each
    environment has its own world and run parameters (a leading axis) and they share the
    tables, as in the rollout (a shared, unbatched world rounds differently in XLA)."""
    layer = env.layer

    def one(key, params, w, shield):
        state, obs = env.reset(key, params)
        drift = jax.random.uniform(jax.random.fold_in(key, 8), (2,), minval=-2.0, maxval=2.0)

        def body(c, t):
            state, obs, total = c
            nominal = layer.nominal(state.sim.sup, obs.x_hat, params)
            jitter = jax.random.uniform(jax.random.fold_in(jax.random.fold_in(key, 7), t),
                                        nominal.shape, minval=-1.0, maxval=1.0)
            noise = (drift + jitter) * obs.v_max
            action = (1 - w) * nominal + w * noise
            state, obs, reward, done, info = env.step(key, state, action, params, shield)
            return (state, obs, total + reward), info["layer"].active

        (state, _, total), active = jax.lax.scan(body, (state, obs, 0.0), jnp.arange(n_steps))
        return env.metrics(state, params), total, jnp.mean(active)

    def run(keys, params, w, shield):
        TRACES["loop"] += 1
        axes = calm_jax.LayerParams(world=0, tables=None, run=0)
        return jax.vmap(one, in_axes=(0, axes, None, None))(keys, params, w, shield)

    return jax.jit(run)


def _per_env(params: list):
    """One environment per entry: world and run parameters stacked, the first's tables."""
    def stack(*a):  # (on the host: a jnp.stack of N_ENVS arrays compiles a program per leaf)
        return jnp.asarray(np.stack(a))

    return params[0].replace(world=jax.tree.map(stack, *[p.world for p in params]),
                             run=jax.tree.map(stack, *[p.run for p in params]))


@pytest.fixture(scope="module")
def gap_runs():
    """R0, R1, R2 x seeds 0, 1 near the first opening, as calm-jax runs them (one batched
    rollout) and as the environment runs them (nominal policy, the runs' keys)."""
    cfgs = [schema.replace(schema.Config(), **NEAR_GAP, **{"robot.name": r, "seed": s})
            for r in ("r0", "r1", "r2") for s in (0, 1)]
    rollout_rows = [r.metrics for r in engine.run_configs(cfgs)]
    eng = engine.Engine()  # (one engine: the world's tables are built once)
    made = [calm_jax.make_env(c, engine=eng) for c in cfgs]
    env = made[0][0]
    pad = [len(cfgs) - 1] * (N_ENVS - len(cfgs))  # (copies of the last run: one loop shape)
    params = _per_env([p for _, p in made] + [made[-1][1]] * len(pad))
    keys = jnp.stack([calm_jax.run_key(c.seed) for c in cfgs + [cfgs[i] for i in pad]])
    metrics, reward, active = _loop(env, int(made[0][1].run.n_steps))(keys, params, 0.0, True)
    m = jax.tree.map(lambda a: a[:len(cfgs)], jax.device_get(metrics))
    reward, active = reward[:len(cfgs)], active[:len(cfgs)]
    env_rows = [report.job_metrics(c, [report.run_metrics(m, i) | {"seed": c.seed}])
                for i, c in enumerate(cfgs)]
    return rollout_rows, env_rows, np.asarray(reward), np.asarray(active)


def test_env_with_the_nominal_policy_reproduces_the_rollout_bit_for_bit(gap_runs):
    rollout_rows, env_rows, _, active = gap_runs
    assert env_rows == rollout_rows  # every metrics.json value, floats bit for bit
    assert active.min() > 0  # the filter acted in every run (the comparison is not vacuous)


def test_reward_is_the_route_progress(gap_runs):
    """No run collided or deadlocked here, so the return is the progress along the route."""
    rollout_rows, _, reward, _ = gap_runs
    assert not any(r["collided"] or "deadlocked" in r["status"] for r in rollout_rows)
    assert np.all(reward > 0.5)  # metres along the route in 2 s


def test_certified_runs_never_collide_under_a_random_policy(gap_runs):
    """N_ENVS environments, vmapped, a random policy (actions up to three times the speed cap) at
    the Gap world's first opening, with the guarantee's preconditions on (noise truncated at
    3 sigma, beta = 100): no certified run collides, where the same runs without the layer
    do; the loop program of ``gap_runs`` (the same shapes: no new compile)."""
    env, params = calm_jax.make_env(**NEAR_GAP, **{
        "perception.noise_trunc": 3.0, "supervisor.betas": [100.0] * 4, "robot.name": "r2"})
    n = N_ENVS
    loop = _loop(env, int(params.run.n_steps))
    keys = jax.vmap(calm_jax.run_key)(jnp.arange(n))
    params = _per_env([params] * n)
    before = TRACES["loop"]
    m, _, active = jax.device_get(loop(keys, params, 1.0, True))
    off, _, _ = jax.device_get(loop(keys, params, 1.0, False))
    assert TRACES["loop"] == before  # gap_runs's program: the same env, length and shapes
    certified = np.asarray(m["certified"])
    assert certified.mean() > 0.5 and np.asarray(active).mean() > 0.05
    assert not np.any(certified & np.asarray(m["collided"]))
    assert np.mean(off["collided"]) > 0.2  # the same actions unfiltered: collisions


def test_layer_output_satisfies_its_rows_for_any_nominal_input():
    """The layer under nominal inputs from anywhere (here: random, up to 5x the speed cap)
    returns an input in the box that satisfies constraint (6) of every obstacle whenever it
    reports feasible, and the supervisor's next state from the same call."""
    layer, params = calm_jax.make_layer(**NEAR_GAP, **{"robot.name": "r2"})
    state = layer.init(params)
    x_hat = jnp.asarray([2.6, 0.3])
    u_noms = jax.random.uniform(jax.random.key(3), (256, 2), minval=-5.0, maxval=5.0)
    u, new, info = jax.jit(jax.vmap(layer, in_axes=(None, None, 0, None)))(
        state, x_hat, u_noms, params)
    assert np.all(np.asarray(info.feasible)) and np.any(np.asarray(info.active))
    assert np.all(np.abs(np.asarray(u)) <= np.asarray(info.v_max)[:, None] + 1e-6)
    assert np.all(np.asarray(new.t) == 1)
    env = np.asarray(info.env)
    assert np.all(env == env[0])  # (one estimate: one envelope whatever u_nom)
    rows = _rows(layer, params, x_hat, env[0])
    slack = jax.vmap(lambda u: constraint_slack(u, *rows))(u)
    live = np.asarray(params.world.obstacle_mask)
    assert np.all(np.asarray(slack)[:, live] >= -1e-5)


def _rows(layer, params, x_hat, env):
    """The constraint rows (G, c, b) of eq. (6) at x_hat, rebuilt from the model's pieces with
    the Lipschitz constants ``env`` the layer reports (``info.env``)."""
    from calm_jax.model.barrier import barrier_terms
    from calm_jax.model.margin import constraint_rows, margin_coefficients
    from calm_jax.model.perception import eps_hat

    run, dyn = params.run, layer.static.dynamics
    bounds = tuple(e * run.eps_scale for e in dyn.error_bounds(
        eps_hat(x_hat, params.world, run.perception)))
    h, lfh, lgh = barrier_terms(x_hat, params.world, dyn)
    a, b = margin_coefficients(jnp.asarray(env), bounds, run.gamma)
    G, c = constraint_rows(h, lfh, lgh, a, run.gamma)
    return G, c, b
