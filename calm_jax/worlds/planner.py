"""Route planner for any world of circles (host-side numpy; a world's route is computed once).

``segment_clearance`` (from ``calm_jax.worlds.polyline``) is re-exported here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from calm_jax.core.constants import D_ROBOT
from calm_jax.worlds.polyline import polyline_length, segment_clearance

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


@dataclasses.dataclass(frozen=True)
class Plan:
    """A planned route. route (P, 2) numpy (padded by repeating the goal; the straight
    start-goal segment when ``ok`` is False); ok: a valid route was found; n_waypoints: real
    waypoints before padding; length [m]; min_clearance: smallest distance of the route to a
    barrier circle (r_k + d_robot / 2) [m]; message: why planning failed ("" when ok)."""

    route: np.ndarray
    ok: bool
    n_waypoints: int
    length: float
    min_clearance: float
    message: str = ""


def _real_circles(centers, radii, mask):
    """The unmasked circles' centers (K', 2) and barrier radii r_k + d_robot / 2 (K',)."""
    c = np.asarray(centers, float).reshape(-1, 2)
    r = np.asarray(radii, float).reshape(-1)
    m = np.ones(len(c), bool) if mask is None else np.asarray(mask, bool).reshape(-1)
    return c[m], r[m] + D_ROBOT / 2


def _pad_route(pts, n_route):
    """pts (N, 2) padded to (n_route, 2) by repeating its last point."""
    pts = np.asarray(pts, float)
    return np.concatenate([pts, np.repeat(pts[-1:], n_route - len(pts), axis=0)])


def _point_clearance(p, c, rb):
    """Clearance min_k ||p - c_k|| - R_k of points p (..., 2) -> (...,) (+inf when K = 0)."""
    if len(c) == 0:
        return np.full(p.shape[:-1], np.inf)
    return np.min(np.linalg.norm(p[..., None, :] - c, axis=-1) - rb, axis=-1)


def _clearance_grid(c, rb, lo, hi, cell, margin, cap):
    """Step 1: the grid of spacing ``cell`` over the box lo..hi shrunk by ``margin`` (by none
    when the box is too small for it) and its clearance field, exact below ``cap`` (all the cost
    and the checks need) and capped at it. -> (nx, ny, nodes (nx * ny, 2), clearance (nx * ny,))
    with node index i * ny + j for grid point (xs[i], ys[j])."""
    m = margin if np.all(hi - lo > 2 * margin + 2 * cell) else 0.0
    xs = np.arange(lo[0] + m, hi[0] - m + 1e-9, cell)
    ys = np.arange(lo[1] + m, hi[1] - m + 1e-9, cell)
    nx, ny = len(xs), len(ys)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    clr = np.full((nx, ny), cap)
    for ck, rk in zip(c, rb, strict=True):
        reach = rk + cap
        i0, i1 = np.searchsorted(xs, [ck[0] - reach, ck[0] + reach])
        j0, j1 = np.searchsorted(ys, [ck[1] - reach, ck[1] + reach])
        if i0 >= i1 or j0 >= j1:
            continue
        d = np.hypot(xs[i0:i1, None] - ck[0], ys[None, j0:j1] - ck[1]) - rk
        np.minimum(clr[i0:i1, j0:j1], d, out=clr[i0:i1, j0:j1])
    return nx, ny, pts, clr.ravel()


def _grid_graph(nx, ny, free, w, cell):
    """Step 2a: the 8-connected graph over the free grid nodes as a sparse (n, n) matrix; an
    edge costs its length times the mean of its end nodes' weights ``w``."""
    from scipy.sparse import coo_matrix

    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, costs = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = idx[max(0, -dx):nx - max(0, dx), max(0, -dy):ny - max(0, dy)].ravel()
        b = idx[max(0, dx):nx + min(0, dx), max(0, dy):ny + min(0, dy)].ravel()
        keep = free[a] & free[b]
        a, b = a[keep], b[keep]
        rows.append(a)
        cols.append(b)
        costs.append(cell * np.hypot(dx, dy) * 0.5 * (w[a] + w[b]))
    n = nx * ny
    return coo_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()


def _connect(p, h_p, pts, free_idx, c, rb, clearance):
    """Step 2b: the nearest (of the 64 nearest) free node joined to p by a segment that keeps
    min(clearance, h_p), p's own clearance; None if there is none."""
    d = np.linalg.norm(pts[free_idx] - p, axis=-1)
    near = free_idx[np.argsort(d)[:64]]
    ok = segment_clearance(p[None], pts[near], c, rb) >= min(clearance, h_p) - 1e-9
    return int(near[np.argmax(ok)]) if np.any(ok) else None


def _shortest_path(graph, s, g):
    """Step 2c: Dijkstra from node s; the node chain s .. g of the cheapest path, or None when g
    is unreachable."""
    from scipy.sparse.csgraph import dijkstra

    dist, pred = dijkstra(graph, directed=False, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):
        return None
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    return chain[::-1]


def _shortcut(path, pclr, c, rb, preferred_clearance, floor):
    """Step 3: from each kept waypoint of ``path`` (N, 2) (clearances ``pclr`` (N,)) jump to
    the farthest later one whose straight segment keeps min(preferred_clearance, the narrowest
    clearance of the path it replaces) (and at least ``floor``). -> the kept waypoints."""
    keep_i, i = [0], 0
    while i < len(path) - 1:
        js = np.arange(i + 1, len(path))
        need = np.minimum(preferred_clearance, np.minimum.accumulate(pclr[i + 1:]))
        need = np.minimum(need, pclr[i]) - 1e-3
        ok = segment_clearance(path[i][None], path[js], c, rb) >= np.maximum(need, floor)
        ok[0] = True
        i = int(js[np.flatnonzero(ok)[-1]])
        keep_i.append(i)
    return path[keep_i]


def _cut_corners_once(route, c, rb, preferred_clearance, floor, n_route):
    """One round of step 4: replace each corner turning by more than 20 degrees by two points
    on its legs (at most 0.5 m and a quarter of each leg from it), when the cut keeps the
    clearance of the corner's legs (capped at preferred_clearance; at least ``floor``) and the
    route stays within ``n_route`` waypoints."""
    out = [route[0]]
    for k in range(1, len(route) - 1):
        a, v, b = out[-1], route[k], route[k + 1]
        u1, u2 = v - a, b - v
        n1, n2 = np.linalg.norm(u1), np.linalg.norm(u2)
        if n1 < 1e-9 or n2 < 1e-9:
            continue
        cos_turn = float(u1 @ u2 / (n1 * n2))
        t = min(0.5, 0.25 * n1, 0.25 * n2)
        q1, q2 = v - t * u1 / n1, v + t * u2 / n2
        need = min(preferred_clearance,
                   float(segment_clearance(a, v, c, rb)),
                   float(segment_clearance(v, b, c, rb))) - 1e-3
        if (cos_turn < np.cos(np.radians(20.0)) and len(route) + len(out) < n_route
                and float(segment_clearance(q1, q2, c, rb)) >= max(need, floor)):
            out += [q1, q2]
        else:
            out.append(v)
    out.append(route[-1])
    return np.asarray(out)


def _check_route(route, c, rb, floor, n_route):
    """Step 5: the exact check of every segment against every circle. -> (min clearance of
    the route, "" or why it fails)."""
    if len(route) > n_route:
        return float("nan"), f"the route needs {len(route)} waypoints > n_route = {n_route}"
    seg = segment_clearance(route[:-1], route[1:], c, rb)
    min_clr = float(np.min(seg)) if len(seg) else float("inf")
    if not (min_clr >= floor - 1e-9 and min_clr > 0):
        return min_clr, f"internal check failed: a segment keeps only {min_clr:.4f} m"
    return min_clr, ""


def _endpoint_problem(start, goal, h_start, h_goal):
    """Why no route can join start and goal (2,): the start, else the goal, lies inside a
    barrier (its clearance h_start, h_goal <= 0); "" when neither does."""
    if h_start <= 0:
        return f"start {start.tolist()} is inside a barrier (clearance {h_start:.3f})"
    if h_goal <= 0:
        return f"goal {goal.tolist()} is inside a barrier (clearance {h_goal:.3f})"
    return ""


def _grid_path(start, goal, h_start, h_goal, c, rb, lo, hi, *, cell, clearance,
               preferred_clearance, clearance_weight, margin):
    """Steps 1-2 of :func:`plan_route`: the clearance grid, its free nodes (clearance >=
    ``clearance``), the step weights 1 + clearance_weight * clip(1 - clr / preferred_clearance,
    0, 1)^2, start and goal (clearances h_start, h_goal) joined to it and the cheapest path.
    -> (path (N, 2) start .. goal, its clearances (N,), "") or (None, None, why it fails)."""
    nx, ny, pts, clr = _clearance_grid(c, rb, lo, hi, cell, margin,
                                       cap=max(preferred_clearance, clearance) + cell)
    free = clr >= clearance
    w = 1.0 + clearance_weight * np.clip(1.0 - clr / preferred_clearance, 0.0, 1.0) ** 2
    graph = _grid_graph(nx, ny, free, w, cell)
    free_idx = np.flatnonzero(free)
    if len(free_idx) == 0:
        return None, None, "no free grid cell (the workspace is blocked)"
    s = _connect(start, h_start, pts, free_idx, c, rb, clearance)
    g = _connect(goal, h_goal, pts, free_idx, c, rb, clearance)
    if s is None or g is None:
        return None, None, (f"the {'start' if s is None else 'goal'} cannot be joined to the "
                            "free space")
    chain = _shortest_path(graph, s, g)
    if chain is None:
        return None, None, "no collision-free route from start to goal"
    path = np.concatenate([start[None], pts[chain], goal[None]])
    pclr = np.concatenate([[h_start], clr[chain], [h_goal]])
    return path, pclr, ""


def plan_route(centers, radii, lo, hi, start, goal, *, mask=None, n_route: int = N_ROUTE,
               cell: float = PLAN_CELL, clearance: float = PLAN_CLEARANCE,
               preferred_clearance: float = PLAN_PREFERRED_CLEARANCE,
               clearance_weight: float = PLAN_CLEARANCE_WEIGHT,
               margin: float = PLAN_MARGIN) -> Plan:
    """Route from start to goal around circles (centers (K, 2), radii (K,), optional mask (K,))
    inside the box lo..hi, for the TRUE geometry with the robot's radius only.

    Algorithm ("clearance-weighted grid Dijkstra with clearance-preserving shortcutting"):

    0. A straight start-goal segment that keeps ``preferred_clearance`` is the route.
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
    c, rb = _real_circles(centers, radii, mask)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    straight = _pad_route(np.stack([start, goal]), n_route)

    def fail(msg):
        return Plan(straight, False, 2, polyline_length(straight), float("nan"), msg)

    h_start, h_goal = float(_point_clearance(start, c, rb)), float(_point_clearance(goal, c, rb))
    if problem := _endpoint_problem(start, goal, h_start, h_goal):
        return fail(problem)
    floor = min(clearance, h_start, h_goal)  # the clearance every segment must keep
    h_straight = float(segment_clearance(start, goal, c, rb))
    if h_straight >= preferred_clearance:  # 0.
        return Plan(straight, True, 2, polyline_length(straight), h_straight)

    path, pclr, problem = _grid_path(  # 1.-2.
        start, goal, h_start, h_goal, c, rb, lo, hi, cell=cell, clearance=clearance,
        preferred_clearance=preferred_clearance, clearance_weight=clearance_weight, margin=margin)
    if problem:
        return fail(problem)
    route = _shortcut(path, pclr, c, rb, preferred_clearance, floor)  # 3.
    for _ in range(2):  # 4.
        route = _cut_corners_once(route, c, rb, preferred_clearance, floor, n_route)
    min_clr, problem = _check_route(route, c, rb, floor, n_route)  # 5.
    if problem:
        return fail(problem)
    return Plan(_pad_route(route, n_route), True, len(route), polyline_length(route), min_clr)


def plan_world(world, **kwargs) -> Plan:
    """:func:`plan_route` for a (single, unbatched) :class:`~.world.World`; its own route is
    ignored. Keyword arguments as for plan_route."""
    w = {k: np.asarray(getattr(world, k)) for k in
         ("centers", "radii", "lo", "hi", "start", "goal", "obstacle_mask")}
    return plan_route(w["centers"], w["radii"], w["lo"], w["hi"], w["start"], w["goal"],
                      mask=w["obstacle_mask"], **kwargs)
