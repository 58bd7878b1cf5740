"""Route geometry and the nominal controller.

A route is a polyline (P, 2) from start to goal (padded by repeating the goal). Progress along
it is the arclength of the closest point; the nominal controller steers at a carrot a fixed
lookahead ahead on the route at the current speed cap.
"""

from __future__ import annotations

import jax.numpy as jnp

LOOKAHEAD = 1.0
"""Carrot distance along the route [m]."""


def _segments(route):
    a, b = route[:-1], route[1:]
    d = b - a
    length = jnp.sqrt(jnp.sum(d**2, -1))
    cum = jnp.concatenate([jnp.zeros((1,), route.dtype), jnp.cumsum(length)])
    return a, d, length, cum


def route_length(route):
    """Total arclength of the polyline; -> ()."""
    return _segments(route)[3][-1]


def route_progress(p, route):
    """Arclength s of the point of the route closest to p; p (2,) -> ()."""
    a, d, length, cum = _segments(route)
    t = jnp.clip(jnp.sum((p[None] - a) * d, -1) / jnp.maximum(length**2, 1e-12), 0.0, 1.0)
    dist2 = jnp.sum((a + t[:, None] * d - p[None]) ** 2, -1)
    dist2 = jnp.where(length > 1e-9, dist2, jnp.inf)
    i = jnp.argmin(dist2)
    return cum[i] + t[i] * length[i]


def route_point(s, route):
    """Point at arclength s (clipped to the route); -> (2,)."""
    a, d, length, cum = _segments(route)
    s = jnp.clip(s, 0.0, cum[-1])
    i = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, length.shape[0] - 1)
    t = jnp.where(length[i] > 1e-9, (s - cum[i]) / jnp.maximum(length[i], 1e-12), 0.0)
    return a[i] + jnp.clip(t, 0.0, 1.0) * d[i]


def nominal_control(x_hat, route, v_max, gain):
    """u_nom = gain * (carrot - x_hat), its norm capped at v_max; -> (2,)."""
    carrot = route_point(route_progress(x_hat, route) + LOOKAHEAD, route)
    u = gain * (carrot - x_hat)
    n = jnp.sqrt(jnp.sum(u**2) + 1e-30)
    return u * jnp.minimum(1.0, v_max / n)
