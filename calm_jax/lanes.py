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

Derivatives: the loop carries none (custom_vmap has no reverse mode); give it stop-gradient
inputs and use its outputs as constants, as the filter does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

CHUNK = 128
"""Lanes per chunk of the compacted body: small enough that a few live lanes cost little,
large enough that the body stays vectorised."""


def while_live(live, body, args, init):
    """``s = init; while live(s): s = body(args, s)``, per instance.

    ``live(s)`` -> ``()`` bool and ``body(args, s)`` -> ``s`` are per-instance functions (they
    must not close over traced values: pass those in ``args``). Under ``vmap`` the body runs on
    the live lanes only (:func:`_compacted`)."""

    @custom_vmap
    def loop(args, init):
        return jax.lax.while_loop(live, lambda s: body(args, s), init)

    @loop.def_vmap
    def _batched(axis_size, in_batched, args, init):
        args, init = (jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,)
                                                                             + jnp.shape(x)),
                                   tree, flags)
                      for tree, flags in zip((args, init), in_batched, strict=True))
        out = _grouped(live, body, args, init, axis_size)
        return out, jax.tree.map(lambda _: True, out)

    return loop(args, init)


def _grouped(live, body, args, s, n):
    """:func:`_compacted` on each of ``jax.device_count()`` equal blocks of the lanes (a batch
    split over devices keeps each device's lanes on it: a compaction across the whole batch
    would gather every lane onto every device)."""
    groups = jax.device_count()
    if groups == 1 or n % groups:
        return _compacted(live, body, args, s, n)

    def split(x):
        return x.reshape((groups, n // groups) + x.shape[1:])

    out = jax.vmap(lambda a, t: _compacted(live, body, a, t, n // groups))(
        jax.tree.map(split, args), jax.tree.map(split, s))
    return jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), out)


def _compacted(live, body, args, s, n):
    """The batched loop over ``n`` lanes: each iteration lists the live lanes first
    (``order``), then runs ``vmap(body)`` on them ``CHUNK`` at a time (a loop of
    ``ceil(live / CHUNK)`` chunks) and scatters each chunk back."""
    chunk = min(n, CHUNK)
    v_live, v_body = jax.vmap(live), jax.vmap(body)

    def iteration(s):
        on = v_live(s)
        count = jnp.sum(on, dtype=jnp.int32)
        slot = jnp.where(on, jnp.cumsum(on, dtype=jnp.int32) - 1, n + chunk)
        # live lanes in order, then n (out of range: a padding lane, dropped on the way back)
        order = jnp.full((n + chunk,), n, jnp.int32).at[slot].set(
            jnp.arange(n, dtype=jnp.int32), mode="drop")

        def one_chunk(i, s):
            lanes = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
            take = jnp.minimum(lanes, n - 1)
            new = v_body(jax.tree.map(lambda x: x[take], args),
                         jax.tree.map(lambda x: x[take], s))
            return jax.tree.map(lambda x, y: x.at[lanes].set(y, mode="drop"), s, new)

        return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, one_chunk, s)

    return jax.lax.while_loop(lambda s: jnp.any(v_live(s)), iteration, s)
