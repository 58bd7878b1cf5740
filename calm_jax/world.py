"""Worlds: circular obstacles, beacons, workspace bounds, start, goal and route.

A :class:`World` is a pytree of arrays so that a batch may hold a different world per run.
Obstacles and beacons are padded to a common count with masks; padded obstacles sit far
outside the workspace with zero radius and are masked out of every barrier.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

D_ROBOT = 1.414
"""Effective diagonal size of the 1 m x 1 m square robot (paper Sec. VI-B)."""

GAP_WIDTHS = (2.50, 2.35, 2.20, 2.05, 1.90, 1.75)
"""Gap world openings, widest first (DESIGN §2)."""

_FAR = 1.0e4  # where padded obstacles and beacons are parked


@dataclasses.dataclass(frozen=True)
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
    def barrier_radii(self) -> jax.Array:
        """Radius of each barrier's zero level set, r_k + d_robot / 2, shape (K,)."""
        return self.radii + D_ROBOT / 2


jax.tree_util.register_dataclass(
    World, data_fields=[f.name for f in dataclasses.fields(World)], meta_fields=[]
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
    """Build a :class:`World` from plain lists, padding to the given counts (host-side)."""
    centers = np.asarray(centers, dtype=float).reshape(-1, 2)
    radii = np.asarray(radii, dtype=float).reshape(-1)
    beacons = np.asarray(beacons, dtype=float).reshape(-1, 2)
    route = np.asarray(route, dtype=float).reshape(-1, 2)
    k, b, p = len(centers), len(beacons), len(route)
    n_obstacles = k if n_obstacles is None else n_obstacles
    n_beacons = b if n_beacons is None else n_beacons
    n_route = p if n_route is None else n_route
    for name, have, want in (("obstacles", k, n_obstacles), ("beacons", b, n_beacons),
                             ("route", p, n_route)):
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
        if _dist_to_polyline(c, route) < r + D_ROBOT / 2 + 2.0:
            continue
        gaps = [np.linalg.norm(c - np.array(o)) - r - ro
                for o, ro in zip(centers, radii, strict=True)]
        if min(gaps) < 0.2:
            continue
        centers.append(tuple(c))
        radii.append(r)
    return make_world(centers, radii, beacons, lo=lo, hi=hi, start=route[0], goal=route[-1],
                      route=route)


def _dist_to_polyline(p, route):
    a, b = route[:-1], route[1:]
    d = b - a
    t = np.clip(np.sum((p - a) * d, -1) / np.sum(d * d, -1), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=-1)))


WORLD_BUILDERS = {
    "gap": lambda wc: gap_world(wc.obstacle_radius, wc.spacing),
    "cluttered": lambda wc: cluttered_world(),
}
"""World name -> builder taking the world config (``calm_jax.config.WorldConf``)."""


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
        world = dataclasses.replace(world, **{name: jnp.asarray(p)})
    return dataclasses.replace(world, route=jnp.asarray(route))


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


def stack_worlds(worlds: Sequence[World]) -> World:
    """Stack equally padded worlds along a new leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *worlds)
