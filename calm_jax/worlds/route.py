"""Route geometry in JAX: a route is a polyline (P, 2) from start to goal (padded by repeating
the goal); progress along it is the arclength of its point closest to the robot."""

from __future__ import annotations

import jax.numpy as jnp

from calm_jax.core.math import value_at_min


def _segments(route):
    """Segment starts, directions, lengths and cumulative arclength of a (P, 2) polyline, as
    x / y components (no size-2 reductions: they are slow library calls on CPU)."""
    ax, ay = route[:-1, 0], route[:-1, 1]
    dx, dy = route[1:, 0] - ax, route[1:, 1] - ay
    length = jnp.sqrt(dx * dx + dy * dy)
    cum = jnp.concatenate([jnp.zeros((1,), route.dtype), jnp.cumsum(length)])
    return ax, ay, dx, dy, length, cum


def route_length(route):
    """Total arclength of the polyline; -> ()."""
    return _segments(route)[-1][-1]


def route_progress(p, route):
    """Arclength s of the point of the route closest to p; p (2,) -> ()."""
    ax, ay, dx, dy, length, cum = _segments(route)
    rx, ry = p[0] - ax, p[1] - ay
    t = jnp.clip((rx * dx + ry * dy) / jnp.maximum(length**2, 1e-12), 0.0, 1.0)
    ex, ey = t * dx - rx, t * dy - ry
    dist2 = jnp.where(length > 1e-9, ex * ex + ey * ey, jnp.inf)
    return value_at_min(dist2, cum[:-1] + t * length)


def route_point(s, route):
    """Point at arclength s (clipped to the route); -> (2,)."""
    ax, ay, dx, dy, length, cum = _segments(route)
    s = jnp.clip(s, 0.0, cum[-1])
    i = jnp.clip(jnp.searchsorted(cum, s, side="right", method="compare_all") - 1, 0,
                 length.shape[0] - 1)
    t = jnp.clip(jnp.where(length[i] > 1e-9, (s - cum[i]) / jnp.maximum(length[i], 1e-12), 0.0),
                 0.0, 1.0)
    return jnp.stack([ax[i] + t * dx[i], ay[i] + t * dy[i]])
