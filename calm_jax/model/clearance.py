"""The paper's metrics: minimal opening w_min (eq. 22), effective clearance c_eff (eq. 21) and
the per-run summary of the running reductions kept by the rollout."""

from __future__ import annotations

import jax.numpy as jnp

from calm_jax.core.constants import D_ROBOT
from calm_jax.core.math import first_argmin, safe_norm, safe_sqrt
from calm_jax.worlds.world import World


def _chords(p, c1, r1, c2, r2):
    v = c2 - c1
    vh = v / jnp.maximum(safe_norm(v), 1e-12)

    def interval(c, r):
        d = c - p
        t = vh[0] * d[0] + vh[1] * d[1]  # components: no batched 2-vector dots on CPU
        px, py = d[0] - t * vh[0], d[1] - t * vh[1]
        return t, safe_sqrt(r**2 - px * px - py * py)

    return interval(c1, r1), interval(c2, r2)


def min_opening(p, c1, r1, c2, r2):
    """w_min of eq. (22): the opening between two circles along the line through p parallel to
    c2 - c1; p, c1, c2 (2,), r1, r2 () -> ()."""
    (t1, s1), (t2, s2) = _chords(p, c1, r1, c2, r2)
    w1 = (t1 - s1) - (t2 + s2)
    w2 = (t2 - s2) - (t1 + s1)
    return jnp.maximum(0.0, jnp.maximum(w1, w2))


def closest_pair(h, world: World):
    """The obstacle with the smallest barrier value and, among those leaving an opening of at
    least d_robot to it (a closed pair of touching circles is no opening), the next one."""
    i = first_argmin(h)
    gap = (safe_norm(world.centers - world.centers[i][None]) - world.radii
           - world.radii[i])
    j = first_argmin(jnp.where((jnp.arange(h.shape[0]) == i) | (gap < D_ROBOT), jnp.inf, h))
    return i, j


def closest_pair_opening(p, world: World, h):
    """(w_min at p between the two obstacles with the smallest h, whether p lies in that
    opening: the line meets both circles and p is between them); h (K,) true barriers."""
    i, j = closest_pair(h, world)
    c1, c2 = world.centers[i], world.centers[j]
    r1, r2 = world.radii[i], world.radii[j]
    (t1, s1), (t2, s2) = _chords(p, c1, r1, c2, r2)
    between = (t1 * t2 < 0) & (s1 > 0) & (s2 > 0)
    return min_opening(p, c1, r1, c2, r2), between


def effective_clearance(w_min):
    """c_eff = w_min - d_robot (eq. 21)."""
    return w_min - D_ROBOT
