"""Host-side numpy geometry of points, segments and polylines (imports nothing of calm_jax).

One projection of points onto segments (:func:`point_segment_distance`) underlies both the
distance of points to a polyline and the clearance of segments from circles. The JAX route
geometry used inside the simulation is ``calm_jax.worlds.route``.
"""

from __future__ import annotations

import numpy as np


def point_segment_distance(p, a, b):
    """Distance of points p to segments a-b; p, a, b (..., 2), broadcast against each other
    -> (...,). A zero-length segment (below 1e-9 m) counts as its point a."""
    d = b - a
    w = p - a
    t = np.clip(np.sum(w * d, -1) / np.maximum(np.sum(d * d, -1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(w - t[..., None] * d, axis=-1)


def point_polyline_distance(p, poly):
    """Distance of points p (..., 2) to the polyline poly (S+1, 2), S >= 1 -> (...,)."""
    p, poly = np.asarray(p, float), np.asarray(poly, float)
    return np.min(point_segment_distance(p[..., None, :], poly[:-1], poly[1:]), axis=-1)


def segment_clearance(a, b, centers, barrier_radii):
    """Distance of the segments a-b to every barrier circle, minimised over circles:
    min_k dist(segment, c_k) - R_k. a, b (..., 2); centers (K, 2); barrier_radii (K,) -> (...,)
    (+inf when K = 0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c, rb = np.asarray(centers, float).reshape(-1, 2), np.asarray(barrier_radii, float)
    if len(c) == 0:
        return np.full(np.broadcast_shapes(a.shape, b.shape)[:-1], np.inf)
    dist = point_segment_distance(c, a[..., None, :], b[..., None, :])
    return np.min(dist - rb, axis=-1)


def polyline_length(pts) -> float:
    """Total length of the polyline pts (N, 2) [m] (0 for a single point)."""
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=-1)))
