"""A batch of runs over their horizons: :func:`calm_jax.sim.step.step` vmapped over the runs
inside an early-exit loop of scanned blocks (or one ``lax.scan`` of ``Static.n_steps`` steps
where records or reverse-mode AD need it), the running statistics updated each step, jitted
per static signature (:func:`batch_rollout`).

Everything a sweep varies (robot variant, noise, gamma, supervisor, seed, world index, and the
horizon in the early-exit loop) is an array leaf of :class:`calm_jax.sim.params.RunParams`;
only shapes and a few switches in :class:`calm_jax.sim.params.Static` change the compiled
program. Worlds and their Lipschitz tables are stacked (W, ...) and each run picks its own by
``world_index``, so runs in different worlds share one compiled call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from calm_jax.core import tree
from calm_jax.core.sharding import per_device
from calm_jax.model.lipschitz import LipschitzTables
from calm_jax.sim import run_stats
from calm_jax.sim.params import RunParams, Static
from calm_jax.sim.step import Transition, init_state, step
from calm_jax.worlds.world import World

EXIT_BLOCK = 50
"""Steps per block of the early-exit loop (a run stops at the first block end after done)."""
RECORD_FIELDS = ("x_hat", "sigma_true", "sigma_star", "eps", "beta", "v_max", "level", "u",
                 "u_nom", "margin", "env", "active")
"""What is kept per step when ``Static.record`` (with the true state ``x`` before the step,
``h_true`` after it and ``alive``): :data:`CONTROL_FIELDS` from the step's
:class:`calm_jax.sim.step.Control`, the others from its :class:`calm_jax.sim.layer.LayerInfo`."""
CONTROL_FIELDS = frozenset({"x_hat", "sigma_true", "u"})


def params_finite(p: RunParams) -> jax.Array:
    """Whether every float leaf of the run's parameters is finite (noise_trunc may be inf)."""
    leaves = [x for path, x in jax.tree_util.tree_leaves_with_path(p)
              if jnp.issubdtype(x.dtype, jnp.floating)
              and not jax.tree_util.keystr(path).endswith("noise_trunc")]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def record(tr: Transition) -> dict:
    """The per-step record of a transition (:data:`RECORD_FIELDS`)."""
    return dict(x=tr.before.x, h_true=jnp.min(tr.h), alive=tr.alive, **{
        k: getattr(tr.control if k in CONTROL_FIELDS else tr.control.info, k)
        for k in RECORD_FIELDS})


def rollout(worlds: World, tables: LipschitzTables, p: RunParams, st: Static):
    """A batch of runs ``p`` (leading axis B), each over its own horizon; worlds/tables
    stacked (W, ...). -> (metrics, records), each with a leading axis B (records
    ``(B, st.n_steps, ...)``; None in the early-exit loop, ``st.n_steps`` None).

    The loops are outside and the step is vmapped inside (``scan(vmap(step))``, equal to
    ``vmap(scan(step))`` run by run): the step is batched once, not again by each loop's
    batching rule. The early-exit loop runs while any run is going and freezes the others,
    as a vmapped ``while_loop`` does."""
    world = jax.vmap(tree.take, in_axes=(None, 0))(worlds, p.world_index)
    key = jax.vmap(lambda seed: jax.random.fold_in(jax.random.key(0), seed))(p.seed)

    def init_one(world, p):
        ok = params_finite(p) & ~jnp.isnan(p.perception.noise_trunc)
        state = init_state(world, p, st, done=~ok)
        return state, run_stats.init_stats(state.x, ok)

    def body_one(c, key, world, tables, p):
        s, r = c
        s, tr = step(s, key, world, tables, p, st)
        with jax.named_scope("statistics"):
            r = run_stats.update(r, tr, world, st)
        return (s, r), (record(tr) if st.record else None)

    # checkpointed step: reverse mode keeps only the carry per step (no cost without AD)
    v_body = jax.checkpoint(jax.vmap(body_one, in_axes=(0, 0, 0, None, 0)))

    def body(c):
        return v_body(c, key, world, tables, p)

    init = jax.vmap(init_one)(world, p)
    v_metrics = jax.vmap(lambda r, s, world, p: run_stats.metrics(r, s, world, p, st))
    if st.n_steps is not None:
        (s, r), recs = jax.lax.scan(lambda c, _: body(c), init, None, length=st.n_steps)
        return v_metrics(r, s, world, p), jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), recs)

    def going(c):
        return (c[0].t < p.n_steps) & ~c[0].done

    def block(c):
        new = jax.lax.scan(lambda c, _: (body(c)[0], None), c, None, length=EXIT_BLOCK)[0]
        return tree.where(going(c), new, c)

    s, r = jax.lax.while_loop(lambda c: jnp.any(going(c)), block, init)
    r = jax.vmap(lambda r, s, world, p: run_stats.finish_frozen(r, s, world, p, st))(
        r, s, world, p)
    return v_metrics(r, s, world, p), None


TRACES = {"batch_rollout": 0}
"""How often the batched rollout was traced (each trace is one compilation)."""


@functools.cache
def batch_rollout(st: Static):
    """jit(rollout) over a batch of runs for one static signature (cached per Static); worlds
    and tables (stacked over worlds) are shared by the batch.

    A batch split over several devices runs as one program per device on its own block of
    runs (:func:`calm_jax.core.sharding.per_device`): the devices never wait for each other inside
    a step (each device's loops, the filter's working-set rounds and the early exit included,
    end when its own runs are done).

    A block of ``k > 1`` whole tiles (``st.tile`` runs, split like the batch) is scanned tile by
    tile (each tile vmapped): its working set then stays in cache (docs/design.md,
    "Performance choices") and each tile stops as soon as its own runs are done.
    Tile j holds runs j, j + k, j + 2k, ... of the block. Results do not depend on the tiling
    or the split."""

    def run(w, t, p):
        TRACES["batch_rollout"] += 1  # Python side effect: runs once per trace only
        return rollout(w, t, p, st)

    def tiled(w, t, p, tile):
        n = jax.tree.leaves(p)[0].shape[0]
        k = n // tile
        if k < 2 or n % tile:
            return run(w, t, p)
        tiles = jax.tree.map(lambda x: jnp.moveaxis(x.reshape((tile, k) + x.shape[1:]), 1, 0), p)
        out = jax.lax.map(lambda q: run(w, t, q), tiles)
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1).reshape((n,) + x.shape[2:]), out)

    def batched(w, t, p):
        n = jax.tree.leaves(p)[0].shape[0]

        def block(w, t, p):  # a device's block of m runs: tiles of st.tile split like the batch
            m = jax.tree.leaves(p)[0].shape[0]
            return tiled(w, t, p, max(st.tile * m // n, 1))

        return per_device(block, n, (False, False, True))(w, t, p)

    return jax.jit(batched)
