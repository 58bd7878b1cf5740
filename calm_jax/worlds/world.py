"""Worlds: circular obstacles, beacons, workspace bounds, start, goal and route.

A :class:`World` is a pytree of arrays so that a batch may hold a different world per run.
Obstacles and beacons are padded to a common count with masks; padded obstacles sit far
outside the workspace with zero radius and are masked out of every barrier. This module holds
the type and its host-side geometry (checks, route openings); the builders of worlds (plain
lists, the Gap, Cluttered and random worlds, the config registry) are
:mod:`calm_jax.worlds.builders`.
"""

from __future__ import annotations

import jax
import numpy as np

from calm_jax.core.constants import D_ROBOT
from calm_jax.core.tree import pytree_dataclass


@pytree_dataclass
class World:
    """One world. Shapes: K obstacles, B beacons, P route waypoints (all padded).

    centers (K, 2), radii (K,), obstacle_mask (K,) bool; beacons (B, 2), beacon_mask (B,) bool;
    lo, hi (2,) workspace corners; start, goal (2,); route (P, 2) polyline from start to goal
    (padded by repeating the goal).
    """

    centers: jax.Array
    radii: jax.Array
    obstacle_mask: jax.Array
    beacons: jax.Array
    beacon_mask: jax.Array
    lo: jax.Array
    hi: jax.Array
    start: jax.Array
    goal: jax.Array
    route: jax.Array

    @property
    def n_obstacles(self) -> int:
        return self.centers.shape[-2]

    @property
    def n_beacons(self) -> int:
        return self.beacons.shape[-2]

    @property
    def n_route(self) -> int:
        return self.route.shape[-2]

    @property
    def barrier_radii(self) -> jax.Array:
        """Radius of each barrier's zero level set, r_k + d_robot / 2, shape (K,)."""
        return self.radii + D_ROBOT / 2


def geometry_problems(world: World) -> list[str]:
    """Start/goal inside the workspace and outside every obstacle's barrier; beacons inside the
    workspace; positive radii. -> list of "field = value: reason" strings (host-side)."""
    w = jax.device_get(world)
    m = np.asarray(w.obstacle_mask)
    c, r = np.asarray(w.centers)[m], np.asarray(w.radii)[m]
    lo, hi = np.asarray(w.lo), np.asarray(w.hi)
    out = []
    if np.any(r <= 0):
        out.append(f"world.radii = {r.tolist()}: every obstacle radius must be > 0")
    for name in ("start", "goal"):
        p = np.asarray(getattr(w, name))
        if np.any(p < lo) or np.any(p > hi):
            out.append(f"world.{name} = {p.tolist()}: outside the workspace {lo.tolist()}"
                       f"..{hi.tolist()}")
        h = np.linalg.norm(p - c, axis=-1) - (r + D_ROBOT / 2)
        if np.any(h <= 0):
            k = int(np.argmin(h))
            out.append(f"world.{name} = {p.tolist()}: inside obstacle {k} (centre "
                       f"{c[k].tolist()}, radius {float(r[k])}; h = {float(h[k]):.3f})")
    b = np.asarray(w.beacons)[np.asarray(w.beacon_mask)]
    bad = np.any((b < lo) | (b > hi), axis=-1)
    if np.any(bad):
        out.append(f"world.beacons = {b[bad].tolist()}: outside the workspace")
    return out


# ---------------------------------------------------------------------------------------------
# The openings a route passes.


def route_openings(world: World, route=None):
    """Openings a route passes: every pair of circles (i, j) whose centre segment the route
    crosses, with the gap ||c_i - c_j|| - r_i - r_j (eq. 22 on the centre line) between their
    surfaces. route (P, 2) defaults to the world's. -> (pairs (M, 2) int, gaps (M,)) numpy,
    host-side. A collision-free route can only cross a centre segment where the two barrier
    discs leave an opening, so these are exactly the openings the robot must squeeze through."""
    w = jax.device_get(world)
    m = np.asarray(w.obstacle_mask)
    c, r = np.asarray(w.centers)[m], np.asarray(w.radii)[m]
    route = np.asarray(w.route if route is None else route, float)
    seg = np.linalg.norm(np.diff(route, axis=0), axis=-1) > 1e-12
    a, b = route[:-1][seg], route[1:][seg]
    i, j = np.triu_indices(len(c), 1)
    if len(i) == 0 or len(a) == 0:
        return np.zeros((0, 2), int), np.zeros((0,))
    p, q = c[i], c[j]

    def orient(u, v, x):  # sign of the cross product (v - u) x (x - u), broadcast (S, M)
        return np.sign((v[..., 0] - u[..., 0]) * (x[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (x[..., 0] - u[..., 0]))

    A, B, P, Q = a[:, None], b[:, None], p[None], q[None]
    crosses = ((orient(A, B, P) * orient(A, B, Q) < 0)
               & (orient(P, Q, A) * orient(P, Q, B) <= 0))
    hit = np.any(crosses, axis=0)
    pairs = np.stack([i[hit], j[hit]], -1)
    gaps = np.linalg.norm(p[hit] - q[hit], axis=-1) - r[i[hit]] - r[j[hit]]
    return pairs, gaps


def narrowest_opening(world: World, route=None) -> float:
    """Narrowest opening [m] the route passes (min gap of :func:`route_openings`; inf if it
    passes between no two circles). Host-side."""
    _, gaps = route_openings(world, route)
    return float(np.min(gaps)) if len(gaps) else float("inf")
