"""Builders of :class:`~calm_jax.worlds.world.World`: from plain lists (:func:`make_world`,
:func:`pad_world`), the Gap and Cluttered worlds of the paper, seeded random cluttered worlds,
and the registry of world names the config may use (:data:`WORLD_BUILDERS`, :func:`build_world`).

Everything here runs host-side in numpy; the result is a World of JAX arrays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from calm_jax.core.constants import D_ROBOT
from calm_jax.worlds import planner
from calm_jax.worlds.polyline import point_polyline_distance
from calm_jax.worlds.world import World, narrowest_opening

GAP_WIDTHS = (2.50, 2.35, 2.20, 2.05, 1.90, 1.75)
"""Gap world openings, widest first (docs/design.md, 'Worlds')."""

_FAR = 1.0e4  # where padded obstacles and beacons are parked


# ---------------------------------------------------------------------------------------------
# A World from plain lists, padded.


def _field(name, value, shape):
    """World field ``name`` as a float numpy array, every value finite: shape "n2" -> (n, 2),
    "n" -> (n,) (an empty value gives n = 0 in both), anything else -> (2,). Raises ValueError
    "world.<name>: ..." otherwise."""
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


def _padded_sizes(have, want):
    """Padded counts (K, B, P) of obstacles, beacons and route waypoints: ``want`` (3,), each
    None (no padding: the count in ``have`` (3,)) or an integer >= that count. Raises
    ValueError naming the field otherwise."""
    sizes = tuple(h if w is None else w for h, w in zip(have, want, strict=True))
    for name, h, w in zip(("obstacles", "beacons", "route"), have, sizes, strict=True):
        if isinstance(w, bool) or not isinstance(w, (int, np.integer)):
            raise ValueError(f"world.{name}: the padded size {w!r} is not an integer")
        if h > w:
            raise ValueError(f"world.{name}: {h} entries do not fit the padded size {w}")
    return sizes


def _padded_world(centers, radii, beacons, lo, hi, start, goal, route,
                  n_obstacles, n_beacons, n_route) -> World:
    """The World of checked numpy fields padded to K = n_obstacles, B = n_beacons, P = n_route:
    padded obstacles and beacons parked at _FAR (radius 0, masked out), the route padded by
    repeating its last waypoint."""
    k, b, p = len(centers), len(beacons), len(route)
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
    a geometry problem (:func:`~calm_jax.worlds.world.geometry_problems`).
    """
    centers = _field("centers", centers, "n2")
    radii = _field("radii", radii, "n")
    beacons = _field("beacons", beacons, "n2")
    route = _field("route", route, "n2")
    lo, hi = _field("lo", lo, "2"), _field("hi", hi, "2")
    start, goal = _field("start", start, "2"), _field("goal", goal, "2")
    if not np.all(lo < hi):
        raise ValueError(f"world.hi = {hi.tolist()}: must exceed world.lo = {lo.tolist()} in "
                         "both coordinates")
    k, b, p = len(centers), len(beacons), len(route)
    sizes = _padded_sizes((k, b, p), (n_obstacles, n_beacons, n_route))
    if len(radii) != k:
        raise ValueError(f"world.radii: {len(radii)} radii for {k} obstacle centres")
    if p < 2:
        raise ValueError(f"world.route: needs at least 2 waypoints, got {p}")
    return _padded_world(centers, radii, beacons, lo, hi, start, goal, route, *sizes)


def pad_world(world: World, n_obstacles: int, n_beacons: int, n_route: int) -> World:
    """Re-pad a world to larger counts (host-side): :func:`make_world` of its real entries."""
    w = jax.device_get(world)
    m, bm = np.asarray(w.obstacle_mask), np.asarray(w.beacon_mask)
    route = np.asarray(w.route)
    return make_world(np.asarray(w.centers)[m], np.asarray(w.radii)[m],
                      np.asarray(w.beacons)[bm], w.lo, w.hi, w.start, w.goal, route,
                      n_obstacles=n_obstacles, n_beacons=n_beacons, n_route=n_route)


# ---------------------------------------------------------------------------------------------
# The paper's Gap and Cluttered worlds.


def gap_world(obstacle_radius: float = 1.0, spacing: float = 4.0) -> World:
    """The Gap world (paper Fig. 9a): six openings along y = 0, widest first.

    Opening i (i = 1..6) is centred at x = i * spacing, between two circles of radius
    ``obstacle_radius`` whose facing sides are w_i apart. Start (0, 0), goal (7 * spacing, 0).
    Beacons (write-up in docs/model.md, "Worlds"): a pair beside each of openings 2-5 gives
    good estimates there (sigma near sigma_min); one beacon sits past opening 6, off the route,
    so opening 1, opening 6 and the start area are poorly covered.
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


# ---------------------------------------------------------------------------------------------
# Random cluttered worlds (seeded).

RANDOM_LO, RANDOM_HI = (-2.0, -8.0), (24.0, 8.0)
"""Workspace of the random cluttered worlds (as the fixed Cluttered world: 26 m x 16 m)."""
RANDOM_START, RANDOM_GOAL = (0.0, -4.0), (22.0, 4.0)
"""Start and goal of the random cluttered worlds (as the fixed Cluttered world)."""
RANDOM_N_OBSTACLES = 36
"""Default number of circles of a random cluttered world (its padded obstacle count)."""
RANDOM_N_PINCHES = 4
"""Default number of opening pairs placed across the corridor (2 beacons at most each)."""


def _gaps_ok(c, r, cs, rs, min_opening):
    """A new circle (c, r) against placed ones (cs, rs): every surface gap is either closed for
    the robot (< d_robot: the barrier discs overlap) or at least min_opening wide."""
    if len(cs) == 0:
        return True
    g = np.linalg.norm(np.asarray(cs) - c, axis=-1) - np.asarray(rs) - r
    return bool(np.all((g < D_ROBOT) | (g >= min_opening)))


@dataclasses.dataclass
class _Layout:
    """A random cluttered world being laid out: its corridor (4, 2) start -> two waypoints ->
    goal, workspace corners lo, hi (2,), start, goal (2,), min_opening [m], and the circles
    (centres cs, radii rs) and beacons placed so far (lists, appended to in draw order)."""

    corridor: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    min_opening: float
    cs: list = dataclasses.field(default_factory=list)
    rs: list = dataclasses.field(default_factory=list)
    beacons: list = dataclasses.field(default_factory=list)

    def fits(self, cc, rr):
        """Whether a circle (centre cc (2,), radius rr) may join: centre inside the workspace,
        surface at least min_opening / 2 from the corridor, barrier at least 0.5 m clear of
        start and goal, and :func:`_gaps_ok` against the circles placed so far."""
        return (np.all(cc >= self.lo) and np.all(cc <= self.hi)
                and point_polyline_distance(cc, self.corridor) - rr >= self.min_opening / 2 - 1e-9
                and min(np.linalg.norm(cc - self.start), np.linalg.norm(cc - self.goal))
                >= rr + D_ROBOT / 2 + 0.5
                and _gaps_ok(cc, rr, self.cs, self.rs, self.min_opening))


def _random_corridor(rng, start, goal):
    """Construction step (1): start -> (x ~ U[5, 9], y ~ U[-5, 5]) -> (x ~ U[13, 17],
    y ~ U[-5, 5]) -> goal, drawn in that order. -> (4, 2)."""
    return np.array([start, (rng.uniform(5.0, 9.0), rng.uniform(-5.0, 5.0)),
                     (rng.uniform(13.0, 17.0), rng.uniform(-5.0, 5.0)), goal])


def _place_pinches(rng, lay: _Layout, n_pinches, pinch_spread, beacon_prob):
    """Construction step (2): up to ``n_pinches`` pairs of circles (radius ~ U[0.7, 1.1])
    across the corridor at arclength s ~ U[2, L - 2], opening width ~ U[min_opening,
    min_opening + pinch_spread], each followed (probability ``beacon_prob``) by two beacons
    2.5 m to either side of the opening, clipped to the workspace; at most 20 draws a pair."""
    corridor = lay.corridor
    seg_len = np.linalg.norm(np.diff(corridor, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    for _ in range(n_pinches * 20):
        if len(lay.rs) >= 2 * n_pinches:
            break
        s = rng.uniform(2.0, cum[-1] - 2.0)
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg_len) - 1)
        d = (corridor[k + 1] - corridor[k]) / seg_len[k]
        point = corridor[k] + (s - cum[k]) * d
        width = rng.uniform(lay.min_opening, lay.min_opening + pinch_spread)
        rr = rng.uniform(0.7, 1.1)
        pair = [np.asarray(x) for x in _opening_pair(point, d, width, rr)]
        if not (lay.fits(pair[0], rr) and lay.fits(pair[1], rr)):
            continue
        lay.cs += pair
        lay.rs += [rr, rr]
        if rng.uniform() < beacon_prob:
            lay.beacons += [np.clip(np.asarray(x), lay.lo, lay.hi)
                            for x in _opening_pair(point, d, 5.0 - 2 * rr, rr)]


def _scatter_circles(rng, lay: _Layout, n_obstacles, radius_range):
    """Construction step (3): circles of centre ~ U[lo, hi] and radius ~ U[radius_range] where
    they fit, until there are ``n_obstacles`` (or after 4000 draws)."""
    r_lo, r_hi = radius_range
    for _ in range(4000):
        if len(lay.rs) >= n_obstacles:
            break
        cc, rr = rng.uniform(lay.lo, lay.hi), rng.uniform(r_lo, r_hi)
        if lay.fits(cc, rr):
            lay.cs.append(cc)
            lay.rs.append(rr)


def _random_attempt(seed, attempt, *, min_opening, n_obstacles, n_pinches, radius_range,
                    pinch_spread, beacon_prob, n_route) -> World | None:
    """One attempt of :func:`random_cluttered_world`, drawn from the generator seeded by
    [seed, attempt]: steps (1)-(3), the planned route, and the check that its narrowest opening
    is >= min_opening. -> the world (K = n_obstacles, B = 2 n_pinches, P = n_route) or None."""
    rng = np.random.default_rng([int(seed), attempt])
    lo, hi = np.asarray(RANDOM_LO), np.asarray(RANDOM_HI)
    start, goal = np.asarray(RANDOM_START), np.asarray(RANDOM_GOAL)
    lay = _Layout(_random_corridor(rng, start, goal), lo, hi, start, goal, min_opening)
    _place_pinches(rng, lay, n_pinches, pinch_spread, beacon_prob)
    _scatter_circles(rng, lay, n_obstacles, radius_range)
    plan = planner.plan_route(lay.cs, lay.rs, lo, hi, start, goal, n_route=n_route)
    if not plan.ok:
        return None
    world = make_world(lay.cs, lay.rs, lay.beacons if lay.beacons else np.zeros((0, 2)), lo, hi,
                       start, goal, plan.route[:plan.n_waypoints], n_obstacles=n_obstacles,
                       n_beacons=2 * n_pinches, n_route=n_route)
    return world if narrowest_opening(world) >= min_opening - 1e-9 else None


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
    opening (:func:`~calm_jax.worlds.world.narrowest_opening`) is >= min_opening by construction
    (checked; a failed attempt is redrawn, up to ``max_tries``). Shapes are fixed by the
    arguments (K = n_obstacles, B = 2 n_pinches, P = n_route or planner.N_ROUTE), so worlds
    stack as they are.
    """
    problems = random_world_problems(min_opening, n_obstacles, n_pinches)
    if problems:
        raise ValueError("; ".join(problems))
    n_route = planner.N_ROUTE if n_route is None else n_route
    for attempt in range(max_tries):
        world = _random_attempt(seed, attempt, min_opening=min_opening, n_obstacles=n_obstacles,
                                n_pinches=n_pinches, radius_range=radius_range,
                                pinch_spread=pinch_spread, beacon_prob=beacon_prob,
                                n_route=n_route)
        if world is not None:
            return world
    raise ValueError(f"random_cluttered_world(seed={seed}): no valid world in {max_tries} "
                     f"attempts (min_opening = {min_opening}, n_obstacles = {n_obstacles})")


# ---------------------------------------------------------------------------------------------
# The worlds a config may name.

WORLD_BUILDERS = {
    "gap": lambda wc: gap_world(wc.obstacle_radius, wc.spacing),
    "cluttered": lambda wc: cluttered_world(),
    "random": lambda wc: random_cluttered_world(wc.table_seed),
}
"""World name -> builder taking the world config (``calm_jax.config.schema.WorldConf``).
``world=random`` is a random cluttered world seeded by ``world.table_seed`` (WorldConf has no
seed field of its own; the same seed keys the world's Lipschitz tables)."""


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
