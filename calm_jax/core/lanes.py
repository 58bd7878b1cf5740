"""A per-instance ``while`` loop whose batched form runs its body only on the lanes still in it.

Under ``vmap`` a ``lax.while_loop`` with a per-lane predicate runs its body on EVERY lane while
any lane is still looping (the finished ones are masked out afterwards). When the loop is rare
work (the filter's extra working-set rounds, its infeasible phase) most of that is wasted.
:func:`while_live` has the plain loop's meaning per instance; its batching rule (a
``jax.custom_batching.custom_vmap``) gathers the live lanes of each iteration into chunks of
:data:`CHUNK`, runs the body on those chunks only and scatters the results back. A batch then
pays in proportion to the lanes that loop, not to its size. Every lane sees exactly the
iterations it would see alone. With several devices the lanes are compacted within each
device's block of the batch (:func:`_grouped`), so a batch split over devices stays split.

That is the CPU's path. On an accelerator (GPU, TPU) the batched loop is the plain masked one
(:func:`_masked`): it runs every lane of a round at once, where chunks of :data:`CHUNK` lanes
would serialise a round into one launch per chunk. Both paths give every lane the same
iterations (tests/test_lanes.py); a floating-point body compiled in the two programs may
still round differently, since XLA fuses, and so contracts into multiply-adds, each program
its own way. :func:`batched_path` says which path a trace takes, and :func:`use_path` sets it
(``calm-jax-bench --lanes`` times both and compares the filter's results).

Derivatives: the loop carries none (custom_vmap has no reverse mode); give it stop-gradient
inputs and use its outputs as constants, as the filter does.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from calm_jax.core import tree

CHUNK = 128
"""Lanes per chunk of the compacted body: small enough that a few live lanes cost little,
large enough that the body stays vectorised."""
PATHS = ("compacted", "masked")
"""The batched loop's two paths (:func:`batched_path`)."""
_chosen: str | None = None  # (set by use_path)


def batched_path() -> str:
    """The path a batched :func:`while_live` traced now takes: what :func:`use_path` set, else
    ``"compacted"`` where JAX's default backend is the CPU and ``"masked"`` elsewhere."""
    if _chosen is not None:
        return _chosen
    return "compacted" if jax.default_backend() == "cpu" else "masked"


@contextlib.contextmanager
def use_path(path: str):
    """Trace batched loops with ``path`` (one of :data:`PATHS`) inside the block (programs
    traced there keep it; a jit cache does not tell the paths apart: trace a fresh
    function)."""
    global _chosen
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS}, got {path!r}")
    previous, _chosen = _chosen, path
    try:
        yield
    finally:
        _chosen = previous


def while_live(live, body, args, init):
    """``s = init; while live(s): s = body(args, s)``, per instance.

    ``live(s)`` -> ``()`` bool and ``body(args, s)`` -> ``s`` are per-instance functions (they
    must not close over traced values: pass those in ``args``). Under ``vmap`` the body runs on
    the live lanes only (:func:`_grouped`), or on every lane while any is live
    (:func:`_masked`; :func:`batched_path`)."""

    @custom_vmap
    def loop(args, init):
        return jax.lax.while_loop(live, lambda s: body(args, s), init)

    @loop.def_vmap
    def _batched(axis_size, in_batched, args, init):
        args, init = (jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,)
                                                                             + jnp.shape(x)),
                                   tree, flags)
                      for tree, flags in zip((args, init), in_batched, strict=True))
        grouped = _grouped if batched_path() == "compacted" else _masked
        out = grouped(live, body, args, init, axis_size)
        return out, jax.tree.map(lambda _: True, out)

    return loop(args, init)


def _masked(live, body, args, s, n):
    """The batched loop over ``n`` lanes as one masked loop: each iteration runs the body on
    every lane and keeps the new state of the live ones, while any lane is live."""
    del n
    v_live, v_body = jax.vmap(live), jax.vmap(body)

    def iteration(s):
        return tree.where(v_live(s), v_body(args, s), s)

    return jax.lax.while_loop(lambda s: jnp.any(v_live(s)), iteration, s)


def _grouped(live, body, args, s, n):
    """The batched loop over ``n`` lanes, compacted within each of ``jax.device_count()``
    equal blocks (a batch split over devices keeps each device's lanes on it: a compaction
    across the whole batch would gather every lane onto every device).

    Each iteration lists every block's live lanes first (``order``, ``(groups, m + chunk)``),
    then runs the body on the ``i``-th ``chunk`` of every block together (a loop of
    ``ceil(max live per block / chunk)`` chunks) and scatters each chunk back. Only the
    gathers, the scatters and the body are batched over the blocks (the body by a nested
    ``vmap``, traced once): the loops carry the whole ``(n, ...)`` state, so no loop is
    re-batched (which would trace the body again per loop level)."""
    # (inside shard_map, a program per device: its lanes are all local)
    manual = jax.sharding.get_abstract_mesh().manual_axes
    groups = 1 if manual or n % jax.device_count() else jax.device_count()
    m = n // groups
    chunk = min(m, CHUNK)
    v_live, v_body = jax.vmap(live), jax.vmap(jax.vmap(body))
    # gathers and scatters batched over the blocks (a batch dimension the partitioner keeps
    # on each block's device; plain indexing by (block, lane) would gather across devices)
    gather = jax.vmap(lambda x, i: x[i])
    scatter = jax.vmap(lambda x, i, y: x.at[i].set(y, mode="drop"))

    def split(x):
        return x.reshape((groups, m) + x.shape[1:])

    @jax.named_scope("compaction")  # (the body inside it has scopes of its own)
    def iteration(s):
        on = split(v_live(s))  # (groups, m)
        count = jnp.max(jnp.sum(on, axis=1, dtype=jnp.int32))
        slot = jnp.where(on, jnp.cumsum(on, axis=1, dtype=jnp.int32) - 1, m + chunk)
        # each block's live lanes in order, then m (out of range: a padding lane, dropped on
        # the way back)
        order = jax.vmap(lambda sl: jnp.full((m + chunk,), m, jnp.int32).at[sl].set(
            jnp.arange(m, dtype=jnp.int32), mode="drop"))(slot)

        def one_chunk(i, s):
            lanes = jax.lax.dynamic_slice_in_dim(order, i * chunk, chunk, axis=1)
            take = jnp.minimum(lanes, m - 1)
            new = v_body(*(jax.tree.map(lambda x: gather(split(x), take), t) for t in (args, s)))
            return jax.tree.map(lambda x, y: scatter(split(x), lanes, y).reshape(x.shape), s, new)

        return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, one_chunk, s)

    return jax.lax.while_loop(lambda s: jnp.any(v_live(s)), iteration, s)
