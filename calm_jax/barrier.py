"""Barrier functions, dynamics and Lie derivatives.

The system is the control-affine single integrator p' = f(p) + g(p) u with f = 0, g = I
(relative degree 1). Lie derivatives are taken by autodiff (JVP / VJP), so a user-defined
barrier or drift works unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.world import D_ROBOT, World

_MASKED_H = 1.0e6  # barrier value reported for padded (masked) obstacles


def drift(p):
    """f(p) of eq. (1): zero for the single integrator; (2,) -> (2,)."""
    return jnp.zeros_like(p)


def input_matrix(p):
    """g(p) of eq. (1): identity for the single integrator; (2,) -> (2, 2)."""
    return jnp.eye(2, dtype=p.dtype)


def circle_barrier(p, center, radius):
    """h(p) = ||p - c|| - (r + d_robot / 2) for one circular obstacle; -> ()."""
    dx, dy = p[0] - center[0], p[1] - center[1]  # components: no reduction over a size-2 axis
    return jnp.sqrt(dx * dx + dy * dy + 1e-30) - (radius + D_ROBOT / 2)


def lie_derivatives(h_fn, p):
    """(h, L_f h, L_g h) of a scalar barrier at p: shapes (), (), (2,)."""
    h, lfh = jax.jvp(h_fn, (p,), (drift(p),))
    grad = jax.grad(h_fn)(p)
    g = input_matrix(p)
    return h, lfh, grad[0] * g[0] + grad[1] * g[1]  # grad @ g, written out (no batched dot)


def barrier_terms(p, world: World):
    """Per-obstacle (h, L_f h, L_g h) at p: shapes (K,), (K,), (K, 2).

    Padded obstacles get h = 1e6 and zero derivatives, so they never bind.
    """
    h, lfh, lgh = jax.vmap(
        lambda c, r: lie_derivatives(lambda z: circle_barrier(z, c, r), p)
    )(world.centers, world.radii)
    m = world.obstacle_mask
    return (jnp.where(m, h, _MASKED_H), jnp.where(m, lfh, 0.0),
            jnp.where(m[:, None], lgh, 0.0))


def true_min_barrier(p, world: World):
    """min_k h_k(p) over real obstacles; (2,) -> ()."""
    return jnp.min(barrier_terms(p, world)[0])
