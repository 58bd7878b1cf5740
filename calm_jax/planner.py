"""Route geometry and the nominal controller.

A route is a polyline (P, 2) from start to goal (padded by repeating the goal). Progress along
it is the arclength of the closest point; the nominal controller steers at a carrot a fixed
lookahead ahead on the route at the current speed cap.
"""

from __future__ import annotations

import jax.numpy as jnp

from calm_jax._math import value_at_min

LOOKAHEAD = 1.0
"""Carrot distance along the route [m]."""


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


def nominal_control(x_hat, route, v_max, gain):
    """u_nom = gain * (carrot - x_hat), its norm capped at v_max; -> (2,)."""
    carrot = route_point(route_progress(x_hat, route) + LOOKAHEAD, route)
    u = gain * (carrot - x_hat)
    n = jnp.sqrt(u[0] * u[0] + u[1] * u[1] + 1e-30)
    return u * jnp.minimum(1.0, v_max / n)


# ---------------------------------------------------------------------------------------------
# General planner for any world of circles (host-side numpy; a world's route is computed once).

import dataclasses as _dataclasses  # noqa: E402

import numpy as _np  # noqa: E402

PLAN_CELL = 0.1
"""Grid resolution of the planner [m]."""
PLAN_CLEARANCE = 0.05
"""Hard clearance the route keeps beyond every barrier radius r_k + d_robot / 2 [m]."""
PLAN_PREFERRED_CLEARANCE = 0.6
"""Clearance below which the planner's cost rises (so it centres the route in openings) [m]."""
PLAN_CLEARANCE_WEIGHT = 2.0
"""Cost of a grid step at zero clearance relative to one in the open: 1 + weight."""
PLAN_MARGIN = 0.5
"""The route keeps this far inside the workspace box (except its start/goal connectors) [m]."""
N_ROUTE = 48
"""Default padded length P of a planned route (waypoints; the goal is repeated)."""


@_dataclasses.dataclass(frozen=True)
class Plan:
    """A planned route. route (P, 2) numpy (padded by repeating the goal; the straight
    start-goal segment when ``ok`` is False); ok: a valid route was found; n_waypoints: real
    waypoints before padding; length [m]; min_clearance: smallest distance of the route to a
    barrier circle (r_k + d_robot / 2) [m]; message: why planning failed ("" when ok)."""

    route: _np.ndarray
    ok: bool
    n_waypoints: int
    length: float
    min_clearance: float
    message: str = ""


def segment_clearance(a, b, centers, barrier_radii):
    """Distance of the segments a-b to every barrier circle, minimised over circles:
    min_k dist(segment, c_k) - R_k. a, b (..., 2); centers (K, 2); barrier_radii (K,) -> (...,)
    (+inf when K = 0). Host-side numpy."""
    a, b = _np.asarray(a, float), _np.asarray(b, float)
    c, rb = _np.asarray(centers, float).reshape(-1, 2), _np.asarray(barrier_radii, float)
    if len(c) == 0:
        return _np.full(_np.broadcast_shapes(a.shape, b.shape)[:-1], _np.inf)
    d = (b - a)[..., None, :]
    w = c - a[..., None, :]
    t = _np.clip(_np.sum(w * d, -1) / _np.maximum(_np.sum(d * d, -1), 1e-18), 0.0, 1.0)
    dist = _np.linalg.norm(w - t[..., None] * d, axis=-1)
    return _np.min(dist - rb, axis=-1)


def _real_circles(centers, radii, mask):
    from calm_jax.world import D_ROBOT

    c = _np.asarray(centers, float).reshape(-1, 2)
    r = _np.asarray(radii, float).reshape(-1)
    m = _np.ones(len(c), bool) if mask is None else _np.asarray(mask, bool).reshape(-1)
    return c[m], r[m] + D_ROBOT / 2


def _pad_route(pts, n_route):
    pts = _np.asarray(pts, float)
    return _np.concatenate([pts, _np.repeat(pts[-1:], n_route - len(pts), axis=0)])


def _polyline_length(pts):
    return float(_np.sum(_np.linalg.norm(_np.diff(pts, axis=0), axis=-1)))


def plan_route(centers, radii, lo, hi, start, goal, *, mask=None, n_route: int = N_ROUTE,
               cell: float = PLAN_CELL, clearance: float = PLAN_CLEARANCE,
               preferred_clearance: float = PLAN_PREFERRED_CLEARANCE,
               clearance_weight: float = PLAN_CLEARANCE_WEIGHT,
               margin: float = PLAN_MARGIN) -> Plan:
    """Route from start to goal around circles (centers (K, 2), radii (K,), optional mask (K,))
    inside the box lo..hi, for the TRUE geometry with the robot's radius only.

    Algorithm ("clearance-weighted grid Dijkstra with clearance-preserving shortcutting"):

    1. Occupancy grid of spacing ``cell`` over the workspace shrunk by ``margin``; a node is free
       when its clearance ``min_k ||p - c_k|| - (r_k + d_robot/2)`` is >= ``clearance``.
    2. Dijkstra (scipy.sparse.csgraph) over the 8-connected free nodes; a step costs its length
       times ``1 + clearance_weight * (1 - clr / preferred_clearance)^2`` (for clr below
       ``preferred_clearance``), so the route keeps to the middle of openings and away from
       obstacles when that is cheap. Start and goal connect to their nearest free node by a
       straight segment that gets no closer to a barrier than they are (or ``clearance``).
    3. Shortcutting: from each kept waypoint jump to the farthest later one whose straight
       segment keeps at least min(preferred_clearance, the narrowest clearance of the grid path
       it replaces), so the route is straight in the open and stays centred in narrow passages.
    4. Corner cutting (two rounds of Chaikin-like cuts at turns over 20 degrees, each cut kept
       only if it keeps the same clearance as the corner it replaces) for the carrot controller.
    5. Exact check of every segment against every circle (clearance >= the smaller of
       ``clearance`` and the start's/goal's own clearance, and > 0).

    Deterministic; no randomness. A failure (start/goal inside a barrier, no connected route,
    more than ``n_route`` waypoints) returns ``ok=False`` with a message, never raises.
    -> :class:`Plan` with a (n_route, 2) route.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    c, rb = _real_circles(centers, radii, mask)
    lo, hi = _np.asarray(lo, float), _np.asarray(hi, float)
    start, goal = _np.asarray(start, float), _np.asarray(goal, float)
    straight = _pad_route(_np.stack([start, goal]), n_route)

    def fail(msg):
        return Plan(straight, False, 2, _polyline_length(straight), float("nan"), msg)

    def clr_pts(p):
        if len(c) == 0:
            return _np.full(p.shape[:-1], _np.inf)
        return _np.min(_np.linalg.norm(p[..., None, :] - c, axis=-1) - rb, axis=-1)

    h_start, h_goal = float(clr_pts(start)), float(clr_pts(goal))
    if h_start <= 0:
        return fail(f"start {start.tolist()} is inside a barrier (clearance {h_start:.3f})")
    if h_goal <= 0:
        return fail(f"goal {goal.tolist()} is inside a barrier (clearance {h_goal:.3f})")
    floor = min(clearance, h_start, h_goal)  # the clearance every segment must keep
    if float(segment_clearance(start, goal, c, rb)) >= preferred_clearance:
        return Plan(straight, True, 2, _polyline_length(straight),
                    float(segment_clearance(start, goal, c, rb)))

    # 1. grid and clearance field
    m = margin if _np.all(hi - lo > 2 * margin + 2 * cell) else 0.0
    xs = _np.arange(lo[0] + m, hi[0] - m + 1e-9, cell)
    ys = _np.arange(lo[1] + m, hi[1] - m + 1e-9, cell)
    nx, ny = len(xs), len(ys)
    pts = _np.stack(_np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    # clearance field, exact below `cap` (all the cost and the checks need), capped above it
    cap = max(preferred_clearance, clearance) + cell
    clr = _np.full((nx, ny), cap)
    for ck, rk in zip(c, rb, strict=True):
        reach = rk + cap
        i0, i1 = _np.searchsorted(xs, [ck[0] - reach, ck[0] + reach])
        j0, j1 = _np.searchsorted(ys, [ck[1] - reach, ck[1] + reach])
        if i0 >= i1 or j0 >= j1:
            continue
        d = _np.hypot(xs[i0:i1, None] - ck[0], ys[None, j0:j1] - ck[1]) - rk
        _np.minimum(clr[i0:i1, j0:j1], d, out=clr[i0:i1, j0:j1])
    clr = clr.ravel()
    free = clr >= clearance
    w = 1.0 + clearance_weight * _np.clip(1.0 - clr / preferred_clearance, 0.0, 1.0) ** 2

    # 2. 8-connected graph over free nodes, Dijkstra
    idx = _np.arange(nx * ny).reshape(nx, ny)
    rows, cols, costs = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = idx[max(0, -dx):nx - max(0, dx), max(0, -dy):ny - max(0, dy)].ravel()
        b = idx[max(0, dx):nx + min(0, dx) or None, max(0, dy):ny + min(0, dy) or None].ravel()
        keep = free[a] & free[b]
        a, b = a[keep], b[keep]
        rows.append(a)
        cols.append(b)
        costs.append(cell * _np.hypot(dx, dy) * 0.5 * (w[a] + w[b]))
    n = nx * ny
    graph = coo_matrix((_np.concatenate(costs), (_np.concatenate(rows), _np.concatenate(cols))),
                       shape=(n, n)).tocsr()

    free_idx = _np.flatnonzero(free)
    if len(free_idx) == 0:
        return fail("no free grid cell (the workspace is blocked)")

    def connect(p, h_p):
        """Nearest free node joined to p by a segment that keeps min(clearance, h_p)."""
        d = _np.linalg.norm(pts[free_idx] - p, axis=-1)
        near = free_idx[_np.argsort(d)[:64]]
        ok = segment_clearance(p[None], pts[near], c, rb) >= min(clearance, h_p) - 1e-9
        return int(near[_np.argmax(ok)]) if _np.any(ok) else None

    s, g = connect(start, h_start), connect(goal, h_goal)
    if s is None or g is None:
        which = "start" if s is None else "goal"
        return fail(f"the {which} cannot be joined to the free space")
    dist, pred = dijkstra(graph, directed=False, indices=s, return_predecessors=True)
    if not _np.isfinite(dist[g]):
        return fail("no collision-free route from start to goal")
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    chain = chain[::-1]
    path = _np.concatenate([start[None], pts[chain], goal[None]])
    pclr = _np.concatenate([[h_start], clr[chain], [h_goal]])

    # 3. clearance-preserving shortcutting
    keep_i, i = [0], 0
    while i < len(path) - 1:
        js = _np.arange(i + 1, len(path))
        need = _np.minimum(preferred_clearance, _np.minimum.accumulate(pclr[i + 1:]))
        need = _np.minimum(need, pclr[i]) - 1e-3
        ok = segment_clearance(path[i][None], path[js], c, rb) >= _np.maximum(need, floor)
        ok[0] = True
        i = int(js[_np.flatnonzero(ok)[-1]])
        keep_i.append(i)
    route = path[keep_i]

    # 4. corner cutting
    for _ in range(2):
        out = [route[0]]
        for k in range(1, len(route) - 1):
            a, v, b = out[-1], route[k], route[k + 1]
            u1, u2 = v - a, b - v
            n1, n2 = _np.linalg.norm(u1), _np.linalg.norm(u2)
            if n1 < 1e-9 or n2 < 1e-9:
                continue
            cos_turn = float(u1 @ u2 / (n1 * n2))
            t = min(0.5, 0.25 * n1, 0.25 * n2)
            q1, q2 = v - t * u1 / n1, v + t * u2 / n2
            need = min(preferred_clearance,
                       float(segment_clearance(a, v, c, rb)),
                       float(segment_clearance(v, b, c, rb))) - 1e-3
            if (cos_turn < _np.cos(_np.radians(20.0)) and len(route) + len(out) < n_route
                    and float(segment_clearance(q1, q2, c, rb)) >= max(need, floor)):
                out += [q1, q2]
            else:
                out.append(v)
        out.append(route[-1])
        route = _np.asarray(out)

    # 5. exact check
    if len(route) > n_route:
        return fail(f"the route needs {len(route)} waypoints > n_route = {n_route}")
    seg = segment_clearance(route[:-1], route[1:], c, rb)
    min_clr = float(_np.min(seg)) if len(seg) else float("inf")
    if not (min_clr >= floor - 1e-9 and min_clr > 0):
        return fail(f"internal check failed: a segment keeps only {min_clr:.4f} m")
    return Plan(_pad_route(route, n_route), True, len(route), _polyline_length(route), min_clr)


def plan_world(world, **kwargs) -> Plan:
    """:func:`plan_route` for a (single, unbatched) ``calm_jax.world.World``; its own route is
    ignored. Keyword arguments as for plan_route."""
    import jax

    w = jax.device_get(world)
    return plan_route(w.centers, w.radii, w.lo, w.hi, w.start, w.goal,
                      mask=w.obstacle_mask, **kwargs)


def plan_worlds(worlds, **kwargs):
    """Plan every world of a sequence; -> (routes (W, P, 2) numpy, ok (W,) bool, plans)."""
    plans = [plan_world(w, **kwargs) for w in worlds]
    return (_np.stack([p.route for p in plans]), _np.array([p.ok for p in plans]), plans)
