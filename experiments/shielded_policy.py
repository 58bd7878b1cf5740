"""A learned policy behind the CALM-CBF safety layer: train it with the layer on, then run it
with the layer on and off on the same seeds.

    python experiments/shielded_policy.py [--iterations 30] [--pairs 16] [--envs 16] [--out DIR]

The task: the Gap world's fifth opening (1.90 m wide, 0.24 m of clearance either side of its
centre line for the robot's 0.707 m radius). Each run starts at rest at a random point of a box
before the opening (x in 17.7..18.3, y in -1.2..1.2: most starts are not in line with it) and
its goal is 0.5 m past it, where the opening still confines the robot to |y| < 0.32 m, so a run
that gets through without touching an obstacle reaches it; 4 s (200 steps of 20 ms). The
robot is R2 (CALM-CBF) with the guarantee's preconditions set: estimation errors truncated at
3 sigma (``perception.noise_trunc=3``) and beta = 100 at every supervisor level, so a certified
run with the layer on cannot collide.

The policy: a one-hidden-layer MLP (tanh, 16 units by default; parameters a pytree, pure
jax.numpy) from the observation to the nominal input ``v_max * tanh(.)`` per axis, always inside
the level's input box. Its features: the estimate relative to the task's start, the vector to
the route's look-ahead point 1 m ahead (what the built-in controller steers at), the unit
direction to the goal, the reported error bound eps and the speed cap v_max. The policy never
sees the obstacles: it has to learn where the opening is from the position.

Training: the env's reward (route progress minus 10 on a first collision; a deadlock needs 5 s
without progress, more than the horizon), summed over the run, layer ON, optimised by an
antithetic evolution strategy (OpenAI-ES: Gaussian perturbations of the flat parameters,
centred-rank fitness shaping, optax Adam on the ES gradient estimate). Why ES and not gradients
through the rollout: the layer's filter is piecewise (which rows are active switches inside the
step), a run freezes once it reached its goal, and the supervisor's level is discrete, so the
rollout's gradient is zero or undefined at exactly the events that matter (touching the filter's
boundary, reaching the goal); ES only needs returns, treats all of that as a black box, and the
population is one more ``jax.vmap`` axis. Every member of an iteration runs on the same fresh
keys (common random numbers), so fitness differences are the policy's, not the noise's.

Evaluation: the trained parameters on held-out seeds (members x envs runs), once with the
layer's filtered input applied (ON) and once with the policy's action applied directly (OFF),
on the same keys, so the same starts and noise. Everything runs through ONE compiled function
(jit of vmap over members of vmap over environments of a ``lax.scan`` over steps): training's
population and the evaluation have the same shapes, and ON/OFF is a traced flag
(:meth:`CalmEnv.step`'s ``shield``). With the flag off the layer still runs, but only to
report what it would have done; a run's
certificate is about the filtered input, so the OFF row reports none. A collision does not end
a run (the robot drives on through the obstacle): it costs the penalty once.

What to expect with the defaults: the return rises within ~5 iterations and plateaus; the
trained policy reaches every goal with the layer ON and no collision, and it has learned to
lean on the layer: it steers into the opening's lower circle and lets the filter slide it
through (the filter is active at almost every step), so with the layer OFF every run collides.

Output: the training curve and an ON / OFF table (mean return, goals reached, collisions,
certified runs, filter activity) and the wall times to stdout; with ``--out DIR`` also
``DIR/shielded_policy.json`` (written atomically). About 40 s on two idle CPU cores with the
defaults (building the world's tables ~5-10 s, the rollout's one compile ~20 s, 30 iterations
~10-15 s, each evaluation under a second); 50-70 s on a shared machine.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

import calm_jax
from calm_jax.io.files import check_output_dir, write_json
from calm_jax.model.nominal import LOOKAHEAD
from calm_jax.sim.env import CalmEnv
from calm_jax.worlds.route import route_point, route_progress

TASK = {
    "world.name": "gap", "world.start": [18.0, 0.0], "world.goal": [20.5, 0.0],
    "robot.name": "r2", "perception.noise_trunc": 3.0, "supervisor.betas": [100.0] * 4,
}
"""The environment's config overrides (the horizon is ``--horizon``): the Gap world's fifth
opening (x = 20), R2 with the guarantee's preconditions (truncated noise, beta = 100)."""
START_BOX = (0.3, 1.2)
"""Half-widths [m] in x and y of the uniform box around ``world.start`` the runs start in."""
EVAL_SEED0 = 1_000_000
"""The evaluation's seeds are EVAL_SEED0, EVAL_SEED0 + 1, ... (training uses 0, 1, ...)."""
TRACES = {"rollouts": 0}
"""How often a rollout function was traced (= compiled): main reports its own count (1)."""


# -- the policy -------------------------------------------------------------------------------

N_FEATURES = 8


def init_policy(key, hidden: int) -> dict:
    """MLP parameters: w1 (F, H), b1 (H,), w2 (H, 2), b2 (2,); the output layer at zero, so
    the untrained policy stands still."""
    return {"w1": jax.random.normal(key, (N_FEATURES, hidden)) / np.sqrt(N_FEATURES),
            "b1": jnp.zeros(hidden), "w2": jnp.zeros((hidden, 2)), "b2": jnp.zeros(2)}


def features(obs: calm_jax.Observation, world) -> jax.Array:
    """(F,) the policy's inputs from an observation and the world's route and goal (the
    position is read relative to the route's start, the task's, not the run's own start)."""
    p = obs.x_hat  # single integrator: the state is the position
    ahead = route_point(route_progress(p, world.route) + LOOKAHEAD, world.route) - p
    to_goal = world.goal - p
    return jnp.concatenate([(p - world.route[0]) / START_BOX[1], ahead,
                            to_goal / jnp.sqrt(jnp.sum(to_goal**2) + 1e-6),
                            jnp.stack([obs.eps / 0.3, obs.v_max])])


def policy(theta: dict, obs: calm_jax.Observation, world) -> jax.Array:
    """The nominal input (2,): ``v_max * tanh(mlp(features))`` per axis."""
    hidden = jnp.tanh(features(obs, world) @ theta["w1"] + theta["b1"])
    return obs.v_max * jnp.tanh(hidden @ theta["w2"] + theta["b2"])


# -- the environment, with or without the layer -----------------------------------------------

def start_of(key, world):
    """The world with its start moved to a uniform point of START_BOX around it."""
    box = jnp.asarray(START_BOX, world.start.dtype)
    return world.replace(start=world.start + jax.random.uniform(
        key, (2,), world.start.dtype, -box, box))


def make_rollouts(env: CalmEnv, unravel, n_steps: int):
    """jit(vmap over members (M) of vmap over environments (N) of one run of n_steps): flat policy
    parameters (M, D), keys (M, N), the env's parameters (shared by all runs) and ``shield``
    () bool; -> dict of (M, N) arrays: return, reached, collided, certified, min_true_h,
    cbf_active_frac. Each run's start is drawn from its key; its noise from the same key."""

    def run(flat, key, params, shield):
        theta = unravel(flat)
        k_start, k_env = jax.random.split(key)
        params = params.replace(world=start_of(k_start, params.world))
        state, obs = env.reset(k_env, params)

        def body(carry, _):
            state, obs, total = carry
            action = policy(theta, obs, params.world)
            state, obs, reward, _, _ = env.step(k_env, state, action, params, shield)
            return (state, obs, total + reward), None

        (state, _, total), _ = jax.lax.scan(body, (state, obs, jnp.zeros(())), None,
                                            length=n_steps)
        m = env.metrics(state, params)
        return {"return": total, **{k: m[k] for k in (
            "reached_goal", "collided", "certified", "min_true_h", "cbf_active_frac")}}

    over_envs = jax.vmap(run, in_axes=(None, 0, None, None))
    over_members = jax.vmap(over_envs, in_axes=(0, 0, None, None))

    def rollouts(flat, keys, params, shield):
        TRACES["rollouts"] += 1
        return over_members(flat, keys, params, shield)

    return jax.jit(rollouts)


# -- the evolution strategy ---------------------------------------------------------------------

def centered_ranks(x):
    """The ranks of x (n,) scaled to [-0.5, 0.5]."""
    ranks = jnp.argsort(jnp.argsort(x))
    return ranks / (x.shape[0] - 1) - 0.5


def make_es_update(opt, sigma: float):
    """jit((flat, opt_state, eps (P, D), fitness (2P,) of flat + sigma eps then flat - sigma eps)
    -> (flat, opt_state)): the antithetic ES gradient of the mean return, to Adam (which
    minimises: it gets the negated estimate)."""

    def update(flat, opt_state, eps, fitness):
        w = centered_ranks(fitness)
        n = eps.shape[0]
        grad = (w[:n] - w[n:]) @ eps / (2 * n * sigma)
        updates, opt_state = opt.update(-grad, opt_state, flat)
        return optax.apply_updates(flat, updates), opt_state

    return jax.jit(update)


def train_keys(iteration: int, n: int):
    """(n,) the run keys of one training iteration: seeds iteration * n + 0 .. n - 1."""
    return jax.vmap(calm_jax.run_key)(iteration * n + jnp.arange(n))


# -- the experiment -----------------------------------------------------------------------------

def summarise(out: dict, shield: bool) -> dict:
    """One table row from the (M, N) results of one evaluation mode."""
    o = {k: np.asarray(v).ravel() for k, v in out.items()}
    return {"layer": "on" if shield else "off", "runs": int(o["return"].size),
            "mean_return": float(o["return"].mean()),
            "reached_goal": int(o["reached_goal"].sum()),
            "collisions": int(o["collided"].sum()),
            "certified": int(o["certified"].sum()) if shield else None,
            "certified_and_collided": int((o["certified"] & o["collided"]).sum())
            if shield else None,
            "min_true_h": float(o["min_true_h"].min()),
            "cbf_active_frac": float(o["cbf_active_frac"].mean()) if shield else None}


def table(rows: list[dict]) -> str:
    head = ("| layer | runs | mean return [m] | goals reached | collisions | certified | "
            "certified and collided | min true h [m] | filter active |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]

    def opt(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    for r in rows:
        lines.append(f"| {r['layer'].upper()} | {r['runs']} | {r['mean_return']:.3f} | "
                     f"{r['reached_goal']} | {r['collisions']} | {opt(r['certified'], 'd')} | "
                     f"{opt(r['certified_and_collided'], 'd')} | {r['min_true_h']:.3f} | "
                     f"{opt(r['cbf_active_frac'], '.1%')} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=30, help="ES iterations")
    ap.add_argument("--pairs", type=int, default=16,
                    help="antithetic pairs per iteration (members = 2 pairs)")
    ap.add_argument("--envs", type=int, default=16,
                    help="environments per member and iteration (the evaluation runs "
                         "members x envs)")
    ap.add_argument("--sigma", type=float, default=0.1, help="ES perturbation scale")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam learning rate")
    ap.add_argument("--hidden", type=int, default=16, help="hidden units of the policy")
    ap.add_argument("--horizon", type=float, default=4.0, help="episode length [s]")
    ap.add_argument("--seed", type=int, default=0, help="policy init and ES noise")
    ap.add_argument("--out", default=None, help="write shielded_policy.json into this folder")
    a = ap.parse_args(argv)
    out_dir = check_output_dir(a.out, "shielded_policy.py") if a.out else None
    timings = {}

    t0 = time.perf_counter()
    env, params = calm_jax.make_env(**TASK, **{"sim.horizon": a.horizon})
    timings["setup_s"] = time.perf_counter() - t0
    n_steps = int(params.run.n_steps)
    print(f"task: {TASK}, horizon {a.horizon} s ({n_steps} steps), start box "
          f"+-{START_BOX} m; setup {timings['setup_s']:.1f} s", flush=True)

    key_init, key_es = jax.random.split(jax.random.key(a.seed))
    flat, unravel = ravel_pytree(init_policy(key_init, a.hidden))
    rollouts = make_rollouts(env, unravel, n_steps)
    opt = optax.adam(a.lr)
    opt_state = opt.init(flat)
    es_update = make_es_update(opt, a.sigma)
    on, off = jnp.asarray(True), jnp.asarray(False)
    members = 2 * a.pairs
    traces = TRACES["rollouts"]

    # training: a Python loop over iterations; each one runs members x envs runs in one call
    curve, t0 = [], time.perf_counter()
    print(f"ES: {flat.size} parameters, {members} members x {a.envs} envs, {a.iterations} "
          "iterations, layer ON", flush=True)
    for it in range(a.iterations):
        eps = jax.random.normal(jax.random.fold_in(key_es, it), (a.pairs, flat.size))
        thetas = jnp.concatenate([flat[None] + a.sigma * eps, flat[None] - a.sigma * eps])
        keys = jnp.broadcast_to(train_keys(it, a.envs), (members, a.envs))  # common keys
        res = rollouts(thetas, keys, params, on)
        fitness = res["return"].mean(axis=1)
        flat, opt_state = es_update(flat, opt_state, eps, fitness)
        curve.append({"iteration": it, "mean_return": float(fitness.mean()),
                      "best_return": float(fitness.max()),
                      "collided_frac": float(res["collided"].mean())})
        if it == 0:
            timings["first_iteration_s"] = time.perf_counter() - t0  # with the compile
        if it % 5 == 0 or it == a.iterations - 1:
            c = curve[-1]
            print(f"  iter {it:3d}  population mean return {c['mean_return']:7.3f} m  "
                  f"best {c['best_return']:7.3f} m  ({time.perf_counter() - t0:5.1f} s)",
                  flush=True)
    timings["train_s"] = time.perf_counter() - t0

    # evaluation: the trained parameters on held-out seeds, the same keys ON and OFF
    keys = jax.vmap(calm_jax.run_key)(EVAL_SEED0 + jnp.arange(members * a.envs))
    keys = keys.reshape(members, a.envs)
    thetas = jnp.broadcast_to(flat, (members, flat.size))
    rows = []
    for shield in (on, off):
        t0 = time.perf_counter()
        res = jax.block_until_ready(rollouts(thetas, keys, params, shield))
        timings[f"eval_{'on' if shield else 'off'}_s"] = time.perf_counter() - t0
        rows.append(summarise(res, bool(shield)))
    timings["rollout_compiles"] = TRACES["rollouts"] - traces

    print(f"\nevaluation: trained policy, {members * a.envs} held-out seeds, the same keys "
          "(starts, noise) with the layer ON and OFF\n")
    print(table(rows))
    print(f"\nwall time: setup {timings['setup_s']:.1f} s, training {timings['train_s']:.1f} s "
          f"(first iteration, with the compile, {timings['first_iteration_s']:.1f} s), "
          f"evaluation ON {timings['eval_on_s']:.2f} s, OFF {timings['eval_off_s']:.2f} s; "
          f"rollout compiles: {timings['rollout_compiles']}")
    result = {"task": TASK, "start_box": list(START_BOX), "args": vars(a),
              "n_steps": n_steps, "curve": curve, "evaluation": rows,
              "timings": timings,
              "policy": jax.tree.map(lambda v: np.asarray(v).tolist(), unravel(flat))}
    if out_dir is not None:
        path = write_json(out_dir / "shielded_policy.json", result)
        print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
