"""Barrier functions of circular obstacles and their Lie derivatives along the dynamics.

The CBF B of an obstacle is built by the dynamics from the circle barrier of its barrier point
(:meth:`calm_jax.dynamics.Dynamics.cbf`: B = h for the single integrator and the unicycle's
look-ahead point, a high-order CBF for the double integrator); its Lie derivatives along
x' = f(x) + g(x) u are taken by autodiff (JVP / VJP), so a user-defined barrier or robot works
unchanged. Collisions are counted on the body's clearance (:func:`clearances`), not on B.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from calm_jax.core.constants import D_ROBOT
from calm_jax.core.math import smooth_norm2
from calm_jax.dynamics import Dynamics
from calm_jax.worlds.world import World

_MASKED_H = 1.0e6  # barrier value reported for padded (masked) obstacles


def circle_barrier(p, center, radius):
    """h(p) = ||p - c|| - (r + d_robot / 2) for one circular obstacle, p (2,); -> ()."""
    return smooth_norm2(p[0] - center[0], p[1] - center[1]) - (radius + D_ROBOT / 2)


def lie_derivatives(h_fn, x, dyn: Dynamics):
    """(h, L_f h, L_g h) of a scalar barrier of the state at x: shapes (), (), (m,)."""
    h, lfh = jax.jvp(h_fn, (x,), (dyn.drift(x),))
    grad = jax.grad(h_fn)(x)
    g = dyn.input_matrix(x)
    lgh = grad[0] * g[0]  # grad @ g, as components (see calm_jax.core.math)
    for i in range(1, x.shape[-1]):
        lgh = lgh + grad[i] * g[i]
    return h, lfh, lgh


def obstacle_barrier(dyn: Dynamics, center, radius):
    """The CBF B(x) the filter enforces for one obstacle (:meth:`Dynamics.cbf`): built on the
    circle barrier of the dynamics' barrier point, its radius inflated by the point's offset
    from the body (so B >= 0 keeps the body clear)."""
    if dyn.barrier_offset:
        radius = radius + dyn.barrier_offset
    return dyn.cbf(lambda q: circle_barrier(q, center, radius))


def barrier_terms(x, world: World, dyn: Dynamics):
    """Per-obstacle (B, L_f B, L_g B) at the state x: shapes (K,), (K,), (K, m).

    Padded obstacles get B = 1e6 and zero derivatives, so they never bind.
    """
    h, lfh, lgh = jax.vmap(
        lambda c, r: lie_derivatives(obstacle_barrier(dyn, c, r), x, dyn)
    )(world.centers, world.radii)
    m = world.obstacle_mask
    return (jnp.where(m, h, _MASKED_H), jnp.where(m, lfh, 0.0),
            jnp.where(m[:, None], lgh, 0.0))


def clearances(x, world: World, dyn: Dynamics):
    """The body's true clearance h(position(x)) of every obstacle (collisions, openings, the
    safety counters); (K,), 1e6 for padded obstacles. For the single integrator it is B."""
    p = dyn.position(x)
    h = jax.vmap(lambda c, r: circle_barrier(p, c, r))(world.centers, world.radii)
    return jnp.where(world.obstacle_mask, h, _MASKED_H)
