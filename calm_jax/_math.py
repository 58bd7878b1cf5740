"""Square roots and norms whose values are exact and whose gradients stay finite at zero
(the double-where trick), so no NaN escapes a gradient through the rollout.

Why 2-vectors are written as components everywhere in calm_jax: on CPU, XLA lowers a
reduction over a size-2 axis (``jnp.sum(v, -1)``, ``v @ w``, ``jnp.linalg.norm``) to a slow
library call, while ``v[0] * w[0] + v[1] * w[1]`` fuses with its neighbours. Modules say
"components" where they rely on this.
"""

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
