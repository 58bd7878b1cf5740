"""The general planner (clearance-weighted grid Dijkstra + shortcutting), its polyline geometry,
the route openings and the random cluttered worlds."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.worlds.builders import (
    CLUTTERED_OPENINGS,
    GAP_WIDTHS,
    WORLD_BUILDERS,
    cluttered_world,
    gap_world,
    make_world,
    random_cluttered_world,
)
from calm_jax.worlds.planner import (
    N_ROUTE,
    PLAN_CLEARANCE,
    plan_route,
    plan_world,
    segment_clearance,
)
from calm_jax.worlds.polyline import point_polyline_distance
from calm_jax.worlds.world import D_ROBOT, narrowest_opening, route_openings


def _dense_min_h(route, centers, radii, step=0.01):
    """Smallest true barrier value along a polyline, from points every `step` metres
    (independent of the planner's own segment distance)."""
    if len(centers) == 0:
        return np.inf
    pts = [route[:1]]
    for a, b in zip(route[:-1], route[1:], strict=True):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    p = np.concatenate(pts)
    d = np.linalg.norm(p[:, None] - np.asarray(centers)[None], axis=-1)
    return float(np.min(d - (np.asarray(radii) + D_ROBOT / 2)))


_coord = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)
_xy = st.tuples(_coord, _coord)


@settings(deadline=None, max_examples=50, derandomize=True)
@given(st.lists(_xy, min_size=2, max_size=6), st.lists(_xy, min_size=1, max_size=12))
def test_point_polyline_distance_matches_dense_sampling(poly, points):
    """Against the nearest of 1001 samples per segment (a zero-length segment is its point):
    the exact distance is a lower bound and within half a sample step of it."""
    poly, p = np.array(poly), np.array(points)
    dist = point_polyline_distance(p, poly)
    assert dist.shape == (len(p),)
    samples = np.concatenate([a + np.linspace(0.0, 1.0, 1001)[:, None] * (b - a)
                              for a, b in zip(poly[:-1], poly[1:], strict=True)])
    brute = np.min(np.linalg.norm(p[:, None] - samples[None], axis=-1), axis=-1)
    half_step = np.max(np.linalg.norm(np.diff(poly, axis=0), axis=-1)) / 1000 / 2
    assert np.all(dist <= brute + 1e-9)
    assert np.all(brute <= dist + half_step + 1e-9)
    # vectorised over any leading shape, equal to the point-by-point values
    assert np.array_equal(point_polyline_distance(p[:, None, None], poly), dist[:, None, None])
    assert np.array_equal([point_polyline_distance(q, poly) for q in p], dist)
    # a segment's clearance from a circle of radius 0 is the same point-segment distance
    np.testing.assert_allclose(
        [np.min([segment_clearance(a, b, q[None], [0.0])
                 for a, b in zip(poly[:-1], poly[1:], strict=True)]) for q in p],
        dist, rtol=0, atol=1e-12)


@st.composite
def circle_worlds(draw):
    """Up to 14 circles in a 12 m x 8 m box, start and goal outside every barrier."""
    k = draw(st.integers(0, 14))
    xy = st.floats(0.0, 1.0, allow_nan=False)
    centers = [(1.0 + 10.0 * draw(xy), -4.0 + 8.0 * draw(xy)) for _ in range(k)]
    radii = [0.3 + 1.0 * draw(xy) for _ in range(k)]
    start, goal = np.array([0.0, draw(st.floats(-3.0, 3.0))]), np.array([12.0, 0.0])
    c, r = np.array(centers).reshape(-1, 2), np.array(radii)
    keep = [i for i in range(k)
            if min(np.linalg.norm(c[i] - start), np.linalg.norm(c[i] - goal))
            > r[i] + D_ROBOT / 2 + 0.05]
    return c[keep], r[keep], start, goal


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(circle_worlds())
def test_route_never_enters_an_obstacle(world):
    centers, radii, start, goal = world
    plan = plan_route(centers, radii, (-1.0, -5.0), (13.0, 5.0), start, goal, n_route=32)
    assert plan.route.shape == (32, 2)
    if not plan.ok:
        assert plan.message
        return
    route = plan.route[:plan.n_waypoints]
    np.testing.assert_allclose(route[0], start)
    np.testing.assert_allclose(plan.route[plan.n_waypoints - 1:], np.repeat(goal[None], 32 -
                               plan.n_waypoints + 1, 0))
    # every segment keeps distance >= barrier radius r_k + d_robot / 2 from every circle
    assert _dense_min_h(plan.route, centers, radii) >= -1e-9
    seg = segment_clearance(route[:-1], route[1:], centers, radii + D_ROBOT / 2)
    assert np.all(seg >= min(PLAN_CLEARANCE, plan.min_clearance) - 1e-9)
    assert plan.min_clearance > 0


def test_a_wall_across_the_workspace_means_no_route():
    centers = [(5.0, y) for y in np.arange(-6.0, 6.01, 1.0)]
    plan = plan_route(centers, [0.8] * len(centers), (-1, -5), (11, 5), (0, 0), (10, 0))
    assert not plan.ok and "no collision-free route" in plan.message
    assert plan.route.shape == (N_ROUTE, 2) and np.all(np.isfinite(plan.route))


def test_start_inside_an_obstacle_is_reported():
    plan = plan_route([(0.5, 0.0)], [0.5], (-5, -5), (5, 5), (0, 0), (4, 0))
    assert not plan.ok and "start" in plan.message


def test_a_gap_too_narrow_for_the_robot_is_not_used():
    """Two circles whose gap (1.3 m) is below d_robot block y = 0: the route goes around."""
    c, r = [(5.0, 1.35), (5.0, -1.35)], [0.7, 0.7]
    plan = plan_route(c, r, (-1, -6), (11, 6), (0, 0), (10, 0))
    assert plan.ok and _dense_min_h(plan.route, np.array(c), np.array(r)) > 0
    w = make_world(c, r, [], (-1, -6), (11, 6), (0, 0), (10, 0), plan.route)
    assert len(route_openings(w)[1]) == 0  # never between the two circles


def test_empty_world_is_a_straight_line_and_planning_is_deterministic():
    plan = plan_route(np.zeros((0, 2)), [], (-1, -1), (11, 1), (0, 0), (10, 0))
    assert plan.ok and plan.n_waypoints == 2 and plan.length == pytest.approx(10.0)
    w = cluttered_world()
    a, b = plan_world(w), plan_world(w)
    assert a.ok and np.array_equal(a.route, b.route)


def test_planner_passes_the_gap_worlds_narrowest_openings():
    """The Gap world's only route runs through all six openings (narrowest 1.75 m)."""
    w = gap_world()
    plan = plan_world(w)
    assert plan.ok
    _, gaps = route_openings(w, plan.route)
    np.testing.assert_allclose(np.sort(gaps)[:6], np.sort(GAP_WIDTHS), atol=1e-5)
    assert narrowest_opening(w) == pytest.approx(1.75, abs=1e-5)


def test_planned_route_in_the_fixed_cluttered_world():
    w = cluttered_world()
    plan = plan_world(w)
    assert plan.ok and plan.min_clearance >= PLAN_CLEARANCE - 1e-9
    m = np.asarray(w.obstacle_mask)
    assert _dense_min_h(plan.route, np.asarray(w.centers)[m], np.asarray(w.radii)[m]) > 0
    # the hand-made route's openings are the documented ones
    assert narrowest_opening(w) == pytest.approx(min(CLUTTERED_OPENINGS), abs=1e-5)
    assert narrowest_opening(w, plan.route) >= 1.75 - 1e-5


@pytest.mark.parametrize("min_opening", [1.6, 1.75, 2.0])
def test_random_world_narrowest_opening_is_at_least_the_minimum(min_opening):
    for seed in range(4):
        w = random_cluttered_world(seed, min_opening=min_opening)
        assert narrowest_opening(w) >= min_opening - 1e-9
        m = np.asarray(w.obstacle_mask)
        c, r = np.asarray(w.centers)[m], np.asarray(w.radii)[m]
        assert _dense_min_h(np.asarray(w.route), c, r) > 0
        # every surface gap is closed for the robot or at least min_opening wide
        i, j = np.triu_indices(len(c), 1)
        g = np.linalg.norm(c[i] - c[j], axis=-1) - r[i] - r[j]
        assert np.all((g < D_ROBOT) | (g >= min_opening - 1e-9))


def test_random_worlds_are_seeded_and_share_shapes():
    a, b, c = random_cluttered_world(7), random_cluttered_world(7), random_cluttered_world(8)
    for f in dataclasses.fields(a):
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        assert np.array_equal(x, y), f.name
        assert x.shape == np.asarray(getattr(c, f.name)).shape, f.name
    assert not np.array_equal(np.asarray(a.centers), np.asarray(c.centers))


def test_random_world_is_a_registered_world_name():
    assert "random" in WORLD_BUILDERS
    cfg = validate(schema.replace(schema.Config(),
                                  **{"world.name": "random", "world.table_seed": 3}))
    assert cfg.world.name == "random"


def test_impossible_minimum_opening_is_an_error():
    with pytest.raises(ValueError, match="min_opening"):
        random_cluttered_world(0, min_opening=1.0)


def test_a_one_row_grid_plans_or_fails_without_raising():
    """A workspace one planner cell high: the diagonal neighbours of a single grid row are
    empty slices (the planner returns a result, it never raises)."""
    plan = plan_route([(5.0, 1.0)], [0.1], (0, 0), (10, 0.05), (0, 0.0), (10, 0.0))
    assert plan.ok and plan.route.shape == (N_ROUTE, 2)
