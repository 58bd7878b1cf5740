"""Square roots and norms whose values are exact and whose gradients stay finite at zero
(the double-where trick), so no NaN escapes a gradient through the rollout; float min/max
reductions as integer reductions that fuse with their producers on CPU.

Why 2-vectors are written as components everywhere in calm_jax: on CPU, XLA lowers a
reduction over a size-2 axis (``jnp.sum(v, -1)``, ``v @ w``, ``jnp.linalg.norm``) to a slow
library call, while ``v[0] * w[0] + v[1] * w[1]`` fuses with its neighbours. Modules say
"components" where they rely on this.
"""

import functools

import jax
import jax.numpy as jnp

TINY_SQUARE = 1e-30
"""Added under :func:`smooth_norm2`'s square root: far below any squared distance in the
simulator, so values are unchanged, and the norm is never 0 (divisions by it stay finite)."""


def safe_sqrt(x):
    """sqrt(max(x, 0)) with zero gradient where x <= 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def norm2(x, y):
    """``sqrt(x^2 + y^2)`` of components with a zero (not NaN) gradient at the origin. (Not
    ``hypot``: our vectors are velocities, positions and normalised rows, far from overflow, and
    ``hypot`` costs several times more.)"""
    return safe_sqrt(x * x + y * y)


def smooth_norm2(x, y):
    """``sqrt(x^2 + y^2 + TINY_SQUARE)``: smooth and > 0 everywhere, for norms that are divided
    by (a unit direction, a speed cap) or differentiated twice (barriers)."""
    return jnp.sqrt(x * x + y * y + TINY_SQUARE)


def safe_norm(v, axis=-1):
    """Euclidean norm along ``axis`` with a zero (not NaN) gradient at v = 0. A size-2 axis
    (every 2-D vector here) is summed as two components (see the module doc)."""
    if v.shape[axis] == 2:
        return norm2(*jnp.moveaxis(v, axis, 0))
    return safe_sqrt(jnp.sum(v**2, axis=axis))


def value_at_min(key, value):
    """``value[argmin(key)]`` along the last axis (exact ties: the smallest ``value``), by two
    plain min-reductions: ``argmin`` is a slow serial reduce on CPU."""
    at_min = key == jnp.min(key, axis=-1, keepdims=True)
    return jnp.min(jnp.where(at_min, value, jnp.inf), axis=-1)


INT_OF_WIDTH = {4: jnp.int32, 8: jnp.int64}
"""The signed integer type of each float width (bytes)."""


def _flip_negative(bits):
    """Flip the magnitude bits of negative integers (its own inverse)."""
    return jnp.where(bits < 0, bits ^ jnp.iinfo(bits.dtype).max, bits)


def ordered_bits(x):
    """The bits of float ``x`` as a signed integer of its width that orders as ``x`` does
    (negative floats' magnitude bits flipped)."""
    return _flip_negative(jax.lax.bitcast_convert_type(x, INT_OF_WIDTH[x.dtype.itemsize]))


def _from_ordered_bits(bits, dtype):
    """The float whose :func:`ordered_bits` are ``bits``."""
    return jax.lax.bitcast_convert_type(_flip_negative(bits), dtype)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def fused_min(x, axis=None):
    """``jnp.min(x, axis)`` of a float array, as an integer min of :func:`ordered_bits`: the
    same value (a NaN anywhere gives NaN; -0.0 counts below +0.0; a subnormal is kept, where
    XLA's CPU float reduction flushes it to zero) and the same derivative (``jnp.min``'s).

    Why: XLA on CPU hands float min/max reductions to a library call that takes no fused
    producers, so every producer is written out first; an integer reduction fuses with them
    (docs/design.md, "Performance choices")."""
    floor = jnp.iinfo(INT_OF_WIDTH[x.dtype.itemsize]).min  # maps back to a NaN
    return _from_ordered_bits(jnp.min(jnp.where(jnp.isnan(x), floor, ordered_bits(x)),
                                      axis=axis), x.dtype)


@fused_min.defjvp
def _fused_min_jvp(axis, primals, tangents):
    # (the integer bits carry no derivative: jnp.min's, computed only under differentiation)
    return (fused_min(primals[0], axis),
            jax.jvp(functools.partial(jnp.min, axis=axis), primals, tangents)[1])


def first_argmin(x):
    """``jnp.argmin(x)`` of a 1-D float array (the first minimum; the first NaN if any) by two
    integer min-reductions that fuse with their producers: ``argmin`` itself is a slow serial
    reduce on CPU."""
    low = fused_min(x)
    at = jnp.where(jnp.isnan(low), jnp.isnan(x), x == low)
    return jnp.min(jnp.where(at, jnp.arange(x.shape[0]), x.shape[0]))
