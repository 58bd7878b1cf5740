"""Worlds: circular obstacles, beacons, workspace bounds, start, goal and route.

A :class:`World` is a pytree of arrays so that a batch may hold a different world per run.
Obstacles and beacons are padded to a common count with masks; padded obstacles sit far
outside the workspace with zero radius and are masked out of every barrier.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.core.constants import D_ROBOT
from calm_jax.core.tree import pytree_dataclass
from calm_jax.worlds import planner
from calm_jax.worlds.polyline import point_polyline_distance

GAP_WIDTHS = (2.50, 2.35, 2.20, 2.05, 1.90, 1.75)
"""Gap world openings, widest first (DESIGN §2)."""

_FAR = 1.0e4  # where padded obstacles and beacons are parked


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


def make_world(
    centers: Sequence[Sequence[float]],
    radii: Sequence[float],
    beacons: Sequence[Sequence[float]],
    lo: Sequence[float],
    hi: Sequence[float],
    start: Sequence[float],
    goal: Sequence[float],
    route: Sequence[Sequence[float]],
    *,
    n_obstacles: int | None = None,
    n_beacons: int | None = None,
    n_route: int | None = None,
) -> World:
    """Build a :class:`World` from plain lists, padding to the given counts (host-side).

    centers (K, 2), radii (K,), beacons (B, 2) (K, B may be 0: pass []), lo, hi, start, goal
    (2,), route (P, 2) with P >= 2; every value finite and lo < hi. Raises ValueError naming
    the field ("world.<name>: ...") otherwise. Obstacle radii may still be <= 0 here: that is
    a geometry problem (:func:`geometry_problems`).
    """
    def array(name, value, shape):  # float array of shape (n, 2), (n,) or (2,), all finite
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"world.{name}: not an array of numbers ({e})") from None
        if shape == "n2":
            a = a.reshape(0, 2) if a.size == 0 else a
            ok, want = a.ndim == 2 and a.shape[1] == 2, "(n, 2)"
        elif shape == "n":
            a = a.reshape(0) if a.size == 0 else a
            ok, want = a.ndim == 1, "(n,)"
        else:
            ok, want = a.shape == (2,), "(2,)"
        if not ok:
            raise ValueError(f"world.{name}: shape {a.shape} is not {want}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"world.{name} = {a.tolist()}: every value must be finite")
        return a

    centers = array("centers", centers, "n2")
    radii = array("radii", radii, "n")
    beacons = array("beacons", beacons, "n2")
    route = array("route", route, "n2")
    lo, hi = array("lo", lo, "2"), array("hi", hi, "2")
    start, goal = array("start", start, "2"), array("goal", goal, "2")
    if not np.all(lo < hi):
        raise ValueError(f"world.hi = {hi.tolist()}: must exceed world.lo = {lo.tolist()} in "
                         "both coordinates")
    k, b, p = len(centers), len(beacons), len(route)
    n_obstacles = k if n_obstacles is None else n_obstacles
    n_beacons = b if n_beacons is None else n_beacons
    n_route = p if n_route is None else n_route
    for name, have, want in (("obstacles", k, n_obstacles), ("beacons", b, n_beacons),
                             ("route", p, n_route)):
        if isinstance(want, bool) or not isinstance(want, (int, np.integer)):
            raise ValueError(f"world.{name}: the padded size {want!r} is not an integer")
        if have > want:
            raise ValueError(f"world.{name}: {have} entries do not fit the padded size {want}")
    if len(radii) != k:
        raise ValueError(f"world.radii: {len(radii)} radii for {k} obstacle centres")
    if p < 2:
        raise ValueError(f"world.route: needs at least 2 waypoints, got {p}")
    pad_c = np.full((n_obstacles - k, 2), _FAR)
    pad_b = np.full((n_beacons - b, 2), _FAR)
    pad_r = np.repeat(route[-1:], n_route - p, axis=0)
    return World(
        centers=jnp.asarray(np.concatenate([centers, pad_c])),
        radii=jnp.asarray(np.concatenate([radii, np.zeros(n_obstacles - k)])),
        obstacle_mask=jnp.asarray(np.arange(n_obstacles) < k),
        beacons=jnp.asarray(np.concatenate([beacons, pad_b])),
        beacon_mask=jnp.asarray(np.arange(n_beacons) < b),
        lo=jnp.asarray(lo, dtype=float),
        hi=jnp.asarray(hi, dtype=float),
        start=jnp.asarray(start, dtype=float),
        goal=jnp.asarray(goal, dtype=float),
        route=jnp.asarray(np.concatenate([route, pad_r])),
    )


def gap_world(obstacle_radius: float = 1.0, spacing: float = 4.0) -> World:
    """The Gap world (paper Fig. 9a): six openings along y = 0, widest first.

    Opening i (i = 1..6) is centred at x = i * spacing, between two circles of radius
    ``obstacle_radius`` whose facing sides are w_i apart. Start (0, 0), goal (7 * spacing, 0).
    Beacons (write-up in README "Model"): a dense pair around each of openings 1-5 gives good
    estimates there (sigma near sigma_min); opening 6 and the start area are poorly covered.
    """
    centers, radii = [], []
    for i, w in enumerate(GAP_WIDTHS, start=1):
        off = w / 2 + obstacle_radius
        centers += [(i * spacing, off), (i * spacing, -off)]
        radii += [obstacle_radius, obstacle_radius]
    x_goal = 7 * spacing
    beacons = [(i * spacing, s * 2.0) for i in range(2, 6) for s in (1, -1)]
    beacons += [(6 * spacing + 1.5, 4.0)]
    return make_world(
        centers, radii, beacons,
        lo=(-2.0, -5.0), hi=(x_goal + 2.0, 5.0),
        start=(0.0, 0.0), goal=(x_goal, 0.0),
        route=[(0.0, 0.0), (x_goal, 0.0)],
    )


def _opening_pair(point, direction, width, radius):
    """Two circles of the given radius whose facing sides are ``width`` apart, centred on
    ``point`` across the route direction."""
    n = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
    off = width / 2 + radius
    return [tuple(point + off * n), tuple(point - off * n)]


CLUTTERED_OPENINGS = (2.40, 2.05, 1.90, 2.20, 1.75)
"""Widths of the openings placed along the Cluttered world's route [m]; narrowest 1.75."""


def cluttered_world(seed: int = 0, n_filler: int = 24, obstacle_radius: float = 0.9) -> World:
    """The Cluttered world (paper Fig. 9b): a bent route through a dense field of circles.

    The route runs (0,-4) -> (7,-4) -> (14,1) -> (22,4); five openings of known widths
    (CLUTTERED_OPENINGS, narrowest 1.75 m) sit on straight parts of it, and ``n_filler`` circles
    of radius 0.5-1.2 m are scattered (seeded) with at least 2 m of clearance beyond their
    barrier from the route. Beacons (2.5 m to either side of openings 2-4, one beside opening 5)
    give good estimates through the middle openings and a moderate one at the narrowest.
    """
    route = np.array([(0.0, -4.0), (7.0, -4.0), (14.0, 1.0), (22.0, 4.0)])
    seg_pts = [(0, 0.45), (1, 0.3), (1, 0.75), (2, 0.3), (2, 0.7)]
    centers, radii, beacons = [], [], []
    for k, ((i, f), w) in enumerate(zip(seg_pts, CLUTTERED_OPENINGS, strict=True)):
        a, b = route[i], route[i + 1]
        point = a + f * (b - a)
        centers += _opening_pair(point, b - a, w, obstacle_radius)
        radii += [obstacle_radius, obstacle_radius]
        if 1 <= k <= 3:
            beacons += _opening_pair(point, b - a, 5.0 - obstacle_radius * 2, obstacle_radius)
        elif k == 4:
            beacons += _opening_pair(point, b - a, 6.0 - obstacle_radius * 2, obstacle_radius)[:1]
    lo, hi = np.array([-2.0, -8.0]), np.array([24.0, 8.0])
    rng = np.random.default_rng(seed)
    tries = 0
    while len(radii) < 10 + n_filler and tries < 20000:
        tries += 1
        c, r = rng.uniform(lo, hi), rng.uniform(0.5, 1.2)
        if point_polyline_distance(c, route) < r + D_ROBOT / 2 + 2.0:
            continue
        gaps = [np.linalg.norm(c - np.array(o)) - r - ro
                for o, ro in zip(centers, radii, strict=True)]
        if min(gaps) < 0.2:
            continue
        centers.append(tuple(c))
        radii.append(r)
    return make_world(centers, radii, beacons, lo=lo, hi=hi, start=route[0], goal=route[-1],
                      route=route)


WORLD_BUILDERS = {
    "gap": lambda wc: gap_world(wc.obstacle_radius, wc.spacing),
    "cluttered": lambda wc: cluttered_world(),
}
"""World name -> builder taking the world config (``calm_jax.config.schema.WorldConf``)."""


def build_world(world_conf) -> World:
    """Build the (unpadded) world a config names, with its start/goal overrides applied (the
    route's first/last waypoints move with them)."""
    world = WORLD_BUILDERS[world_conf.name](world_conf)
    route = np.array(world.route)
    for name in ("start", "goal"):
        value = getattr(world_conf, name, None)
        if value is None:
            continue
        if len(value) != 2:
            raise ValueError(f"world.{name} = {list(value)!r}: needs two coordinates [x, y]")
        p = np.asarray(value, dtype=route.dtype)
        if name == "start":
            route[0] = p
        else:  # the goal and its padding copies
            route[np.all(route == route[-1], axis=-1)] = p
        world = world.replace(**{name: jnp.asarray(p)})
    return world.replace(route=jnp.asarray(route))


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


def pad_world(world: World, n_obstacles: int, n_beacons: int, n_route: int) -> World:
    """Re-pad a world to larger counts (host-side)."""
    w = jax.device_get(world)
    m, bm = np.asarray(w.obstacle_mask), np.asarray(w.beacon_mask)
    route = np.asarray(w.route)
    return make_world(np.asarray(w.centers)[m], np.asarray(w.radii)[m],
                      np.asarray(w.beacons)[bm], w.lo, w.hi, w.start, w.goal, route,
                      n_obstacles=n_obstacles, n_beacons=n_beacons, n_route=n_route)


# ---------------------------------------------------------------------------------------------
# Random cluttered worlds (seeded) and the narrowest opening along a route.

RANDOM_LO, RANDOM_HI = (-2.0, -8.0), (24.0, 8.0)
"""Workspace of the random cluttered worlds (as the fixed Cluttered world: 26 m x 16 m)."""
RANDOM_START, RANDOM_GOAL = (0.0, -4.0), (22.0, 4.0)
"""Start and goal of the random cluttered worlds (as the fixed Cluttered world)."""
RANDOM_N_OBSTACLES = 36
"""Default number of circles of a random cluttered world (its padded obstacle count)."""
RANDOM_N_PINCHES = 4
"""Default number of opening pairs placed across the corridor (2 beacons at most each)."""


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


def _gaps_ok(c, r, cs, rs, min_opening):
    """A new circle (c, r) against placed ones (cs, rs): every surface gap is either closed for
    the robot (< d_robot: the barrier discs overlap) or at least min_opening wide."""
    if len(cs) == 0:
        return True
    g = np.linalg.norm(np.asarray(cs) - c, axis=-1) - np.asarray(rs) - r
    return bool(np.all((g < D_ROBOT) | (g >= min_opening)))


def random_world_problems(min_opening: float, n_obstacles: int,
                          n_pinches: int = RANDOM_N_PINCHES) -> list[str]:
    """Why :func:`random_cluttered_world` can build no world for these settings, whatever the
    seed (empty if it can): "name = value: reason" per problem."""
    p = []
    least = D_ROBOT + 2 * planner.PLAN_CLEARANCE
    if not min_opening >= least:
        p.append(f"min_opening = {min_opening!r}: must be >= d_robot + 2 * planner clearance = "
                 f"{least:.3f} m (no route could keep the planner's clearance)")
    if not n_obstacles >= 2 * n_pinches:
        p.append(f"n_obstacles = {n_obstacles!r}: must be >= {2 * n_pinches} (the "
                 f"{n_pinches} pinch pairs across the corridor)")
    return p


def random_cluttered_world(seed: int = 0, *, min_opening: float = 1.75,
                           n_obstacles: int = RANDOM_N_OBSTACLES,
                           n_pinches: int = RANDOM_N_PINCHES,
                           radius_range: tuple[float, float] = (0.5, 1.2),
                           pinch_spread: float = 0.6, beacon_prob: float = 0.75,
                           n_route: int | None = None, max_tries: int = 20) -> World:
    """A seeded random cluttered world whose planned route exists and whose every opening on
    that route is at least ``min_opening`` wide (host-side numpy; deterministic per seed).

    Workspace, start and goal as the fixed Cluttered world (RANDOM_LO/HI, RANDOM_START/GOAL).
    Construction: (1) a random corridor start -> two random waypoints -> goal; (2) ``n_pinches``
    pairs of circles across the corridor, opening widths uniform in [min_opening, min_opening +
    pinch_spread], each with (probability ``beacon_prob``) two beacons 2.5 m to either side;
    (3) circles of radius in ``radius_range`` at uniform random places until ``n_obstacles``
    (or 4000 draws). Every circle keeps its surface at least min_opening / 2 from the corridor
    (so a route exists), at least 0.5 m of barrier clearance from start and goal, and every
    surface gap between two circles is either < d_robot (closed: the barrier discs overlap) or
    >= min_opening. The route is then planned by :func:`calm_jax.worlds.planner.plan_route`; as any
    collision-free route can only pass between two circles through an open gap, its narrowest
    opening (:func:`narrowest_opening`) is >= min_opening by construction (checked; a failed
    attempt is redrawn, up to ``max_tries``). Shapes are fixed by the arguments (K =
    n_obstacles, B = 2 n_pinches, P = n_route or planner.N_ROUTE), so worlds stack as they are.
    """
    problems = random_world_problems(min_opening, n_obstacles, n_pinches)
    if problems:
        raise ValueError("; ".join(problems))
    n_route = planner.N_ROUTE if n_route is None else n_route
    lo, hi = np.asarray(RANDOM_LO), np.asarray(RANDOM_HI)
    start, goal = np.asarray(RANDOM_START), np.asarray(RANDOM_GOAL)
    r_lo, r_hi = radius_range
    for attempt in range(max_tries):
        rng = np.random.default_rng([int(seed), attempt])
        corridor = np.array([start, (rng.uniform(5.0, 9.0), rng.uniform(-5.0, 5.0)),
                             (rng.uniform(13.0, 17.0), rng.uniform(-5.0, 5.0)), goal])
        cs, rs, beacons = [], [], []

        def fits(cc, rr, cs=cs, rs=rs, corridor=corridor):
            return (np.all(cc >= lo) and np.all(cc <= hi)
                    and point_polyline_distance(cc, corridor) - rr >= min_opening / 2 - 1e-9
                    and min(np.linalg.norm(cc - start), np.linalg.norm(cc - goal))
                    >= rr + D_ROBOT / 2 + 0.5
                    and _gaps_ok(cc, rr, cs, rs, min_opening))

        seg_len = np.linalg.norm(np.diff(corridor, axis=0), axis=-1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        for _ in range(n_pinches * 20):
            if len(rs) >= 2 * n_pinches:
                break
            s = rng.uniform(2.0, cum[-1] - 2.0)
            k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg_len) - 1)
            d = (corridor[k + 1] - corridor[k]) / seg_len[k]
            point = corridor[k] + (s - cum[k]) * d
            width = rng.uniform(min_opening, min_opening + pinch_spread)
            rr = rng.uniform(0.7, 1.1)
            pair = [np.asarray(x) for x in _opening_pair(point, d, width, rr)]
            if not (fits(pair[0], rr) and fits(pair[1], rr)):
                continue
            cs += pair
            rs += [rr, rr]
            if rng.uniform() < beacon_prob:
                beacons += [np.clip(np.asarray(x), lo, hi)
                            for x in _opening_pair(point, d, 5.0 - 2 * rr, rr)]
        for _ in range(4000):
            if len(rs) >= n_obstacles:
                break
            cc, rr = rng.uniform(lo, hi), rng.uniform(r_lo, r_hi)
            if fits(cc, rr):
                cs.append(cc)
                rs.append(rr)
        plan = planner.plan_route(cs, rs, lo, hi, start, goal, n_route=n_route)
        if not plan.ok:
            continue
        world = make_world(cs, rs, beacons if beacons else np.zeros((0, 2)), lo, hi, start,
                           goal, plan.route[:plan.n_waypoints], n_obstacles=n_obstacles,
                           n_beacons=2 * n_pinches, n_route=n_route)
        if narrowest_opening(world) >= min_opening - 1e-9:
            return world
    raise ValueError(f"random_cluttered_world(seed={seed}): no valid world in {max_tries} "
                     f"attempts (min_opening = {min_opening}, n_obstacles = {n_obstacles})")


WORLD_BUILDERS["random"] = lambda wc: random_cluttered_world(wc.table_seed)
"""``world=random``: a random cluttered world seeded by ``world.table_seed`` (WorldConf has no
seed field of its own; the same seed keys the world's Lipschitz tables)."""
