"""Square roots and norms whose values are exact and whose gradients stay finite at zero
(the double-where trick), so no NaN escapes a gradient through the rollout."""

import jax.numpy as jnp


def safe_sqrt(x):
    """sqrt(max(x, 0)) with zero gradient where x <= 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def norm2(x, y):
    """``sqrt(x^2 + y^2)`` of components with a zero (not NaN) gradient at the origin. (Not
    ``hypot``: our vectors are velocities, positions and normalised rows, far from overflow, and
    ``hypot`` costs several times more.)"""
    return safe_sqrt(x * x + y * y)


def safe_norm(v, axis=-1):
    """Euclidean norm along ``axis`` with a zero (not NaN) gradient at v = 0. A size-2 axis
    (every 2-D vector here) is summed as two components: a reduction over it is a slow
    library call on CPU."""
    if v.shape[axis] == 2:
        return norm2(*jnp.moveaxis(v, axis, 0))
    return safe_sqrt(jnp.sum(v**2, axis=axis))


def value_at_min(key, value):
    """``value[argmin(key)]`` along the last axis (exact ties: the smallest ``value``), by two
    plain min-reductions: ``argmin`` is a slow serial reduce on CPU."""
    at_min = key == jnp.min(key, axis=-1, keepdims=True)
    return jnp.min(jnp.where(at_min, value, jnp.inf), axis=-1)
