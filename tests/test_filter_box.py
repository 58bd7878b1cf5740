"""Safety filter on per-axis, possibly asymmetric input boxes ``lo_i <= u_i <= hi_i`` (a
unicycle's forward speed in ``[v_min, v_max]`` with ``v_min`` 0, negative or positive, a
double integrator's acceleration box) against the independent solvers of
tests/helpers/filter_problems.py, which read a box argument as a half-width or as a ``(2, 2)``
array ``[lo, hi]``. Costs about 80 s alone by default on 2 cores, most of it
compiles; less after tests/test_filter.py in the same process (shared programs). The scalar
box against its array (~40 s, the gradients in a box) is ``slow`` (CI runs it)."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers.filter_problems import (  # noqa: E402
    K_ALL,
    K_SMALL,
    N_GRAD,
    as_float32,
    batched_grads,
    box_bounds,
    check_contract,
    check_least_violating,
    clustered_instances,
    compare_with_reference,
    extreme_instance,
    filter_args,
    filter_small,
    filter_small_conservative,
    in_box,
    live_rows,
    magnitude,
    random_instance,
    references,
    row_slack,
    run_all_rows,
    run_batch,
    solve_padded,
    stack_instances,
)
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

LO_KINDS = ("zero", "negative", "positive")  # lo_0: u = 0 on a face, inside, outside the box


def _random_box(rng, v, lo_kind):
    """A ``(2, 2)`` box ``[lo, hi]`` of scale ``v``: axis 0 like a unicycle's forward speed,
    ``lo_0`` 0, negative (now and then ``-hi_0``: a double integrator's box) or positive (the
    box excludes ``u = 0``); axis 1 symmetric or shifted (now and then off the origin); rarely
    an axis with ``hi < lo`` (pinned to ``lo``)."""
    lo0 = {"zero": 0.0, "negative": -v * rng.uniform(0.05, 1.5),
           "positive": v * rng.uniform(0.05, 0.8)}[lo_kind]
    hi0 = -lo0 if lo_kind == "negative" and rng.random() < 0.3 else lo0 + v * rng.uniform(0.2, 2.0)
    half1 = v * rng.uniform(0.2, 1.5)
    mid1 = 0.0 if rng.random() < 0.5 else half1 * rng.uniform(-1.5, 1.5)
    box = np.array([[lo0, mid1 - half1], [hi0, mid1 + half1]])
    if rng.random() < 0.04:
        axis = rng.integers(2)
        box[1, axis] = box[0, axis] - v * rng.uniform(0.0, 1.0)
    return box


def _with_boxes(rng, instances):
    """``instances`` with their half-width ``v`` replaced by random boxes of that scale, the
    kinds of ``lo_0`` in turn."""
    return [dict(inst, v=_random_box(rng, inst["v"], LO_KINDS[n % 3]))
            for n, inst in enumerate(instances)]


def _all_rows_on_small(instances, out):
    """The instances with at most K_ALL live rows and the filter with all rows in one round
    (working_set=None) on them, by run_all_rows (one compile for every test, test_filter's
    too) -> (those instances, truncated to K_ALL rows; their pruned results; the all-rows
    results)."""
    small = [n for n, inst in enumerate(instances) if inst["mask"].sum() <= K_ALL]
    assert len(small) > 0
    sub = [{key: x[:K_ALL] if key in ("G", "c", "b", "mask") else x for key, x in inst.items()}
           for inst in (instances[n] for n in small)]
    return sub, jax.tree.map(lambda x: x[small], out), run_all_rows(stack_instances(sub))


def _check_against_references(instances, out, cone):
    """Optimum vs the reference on every robustly feasible instance, flags, and the
    least-violating input of every infeasible one -> (compared, infeasible checked)."""
    worst_gap, worst_du, worst_slack, n_compared, _, disagree = compare_with_reference(
        instances, out, *references(cone))
    assert out.converged.all()
    assert worst_slack >= -1e-9 and not disagree
    assert worst_gap <= 1e-8  # clarabel solves to 1e-11
    if not cone:
        assert worst_du <= 1e-9  # exact closed forms vs quadprog
    n_infeasible, minmax_gap = check_least_violating(instances, out)
    assert minmax_gap <= 1e-8
    return n_compared, n_infeasible


def _check_all_rows(instances, out, cone):
    """working_set=None on the instances with K <= K_ALL: the same references hold, and the
    flags are those of the rollout's working set -> number of instances."""
    sub, pruned, full = _all_rows_on_small(instances, out)
    _check_against_references(sub, full, cone)
    np.testing.assert_array_equal(full.feasible, pruned.feasible)
    return len(sub)


@pytest.mark.parametrize("cone", [False, True])
def test_random_instances_match_references(cone):
    """Random rows (random_instance, degenerate rows included) in asymmetric boxes: the
    optimum equals quadprog / clarabel on all rows, flags agree away from the boundary,
    infeasible instances get the least-violating input; all rows in one round agree."""
    rng = np.random.default_rng(20 + cone)
    instances = _with_boxes(rng, [random_instance(rng, cone=cone) for _ in range(400)])
    batch = stack_instances(instances)
    out = run_batch(batch)  # the rollout's working set
    n_compared, n_infeasible = _check_against_references(instances, out, cone)
    print(f"\nbox, b{'>' if cone else '='}0: {n_compared} compared, {n_infeasible} infeasible")
    assert n_compared > 60 and n_infeasible > 50
    assert _check_all_rows(instances, out, cone) > 100


@pytest.mark.parametrize("cone", [False, True])
def test_clustered_instances_match_references(cone):
    """The held-out clustered instances (ring / channel of nearly active rows, K up to 64) in
    asymmetric boxes, with the rollout's working set; and those with K <= 12 with all rows in
    one round (working_set=None)."""
    rng = np.random.default_rng(30 + cone)
    instances = _with_boxes(rng, clustered_instances(rng, 200, cone))
    out = run_batch(stack_instances(instances))
    n_compared, n_infeasible = _check_against_references(instances, out, cone)
    print(f"\nclustered box, b{'>' if cone else '='}0: {n_compared} compared, "
          f"{n_infeasible} infeasible, rounds mean {out.rounds.mean():.2f} max {out.rounds.max()}")
    assert n_compared > 40 and n_infeasible > 10
    assert _check_all_rows(instances, out, cone) > 50


@pytest.mark.slow  # (about 40 s: the gradients in a box; CI runs -m slow)
def test_scalar_box_equals_its_array():
    """A half-width v and the array [[-v, -v], [v, v]] give bit-identical results (float64,
    batched; float32, one at a time) and gradients equal to rounding (float64: the derivative
    is a custom_jvp's, compiled per box form, where XLA may round a sum's last bit
    differently). (The shapes of other tests' programs: nothing new to compile but the
    gradients in a box.)"""
    rng = np.random.default_rng(40)
    sym = np.array([[-1.0, -1.0], [1.0, 1.0]])

    def boxed(inst):
        return dict(inst, v=inst["v"] * sym)

    def assert_same(x, y):
        for field, a, b in zip(x._fields, x, y, strict=True):
            a, b = np.asarray(a), np.asarray(b)
            assert a.dtype == b.dtype and np.array_equal(a, b), field

    instances = [random_instance(rng, cone=n % 2 == 1) for n in range(400)]
    assert_same(run_batch(stack_instances(instances)),
                run_batch(stack_instances([boxed(i) for i in instances])))
    for n in range(40):
        inst = random_instance(rng, cone=n % 2 == 1, k_max=K_SMALL)
        assert_same(*(filter_small(*filter_args(i, np.float32)) for i in (inst, boxed(inst))))
    small = [random_instance(rng, cone=n % 2 == 1, k_max=K_SMALL) for n in range(N_GRAD)]
    (g_s, f_s), (g_b, f_b) = (batched_grads(*filter_args(stack_instances(i)))
                              for i in (small, [boxed(i) for i in small]))
    assert np.array_equal(f_s, f_b)
    for x, y in zip(g_s, g_b, strict=True):  # u_nom, G, c, b
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


@st.composite
def _extreme_box_instance(draw):
    """:func:`extreme_instance` in boxes [lo, lo + width] per axis (magnitudes 1e-8 .. 1e8,
    zero included), now and then inverted (hi < lo)."""
    inst = draw(extreme_instance())
    lo = np.array([draw(magnitude()) for _ in range(2)])
    hi = lo + np.array([draw(magnitude(signed=False)) for _ in range(2)])
    if draw(st.integers(0, 9)) == 0:
        hi, lo = lo, hi
    return dict(inst, v=np.stack([lo, hi]))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(_extreme_box_instance())
def test_finite_and_truthful_in_a_box(inst):
    """u lies in the box and satisfies every row whenever ``feasible`` (float64)."""
    check_contract(filter_small(*filter_args(inst)), inst, rtol=1e-10)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(_extreme_box_instance())
def test_finite_and_truthful_in_a_box_float32(inst):
    inst32 = as_float32(inst)
    out = filter_small(*filter_args(inst32, np.float32))
    assert out.u.dtype == jnp.float32
    check_contract(out, inst32, rtol=1e-6)


def test_known_answers_in_asymmetric_boxes():
    forward = [[0.0, -1.0], [1.0, 1.0]]  # a unicycle that cannot reverse: 0 <= u_0 <= 1
    # no rows: the per-axis clip, u = 0 on a face
    out = solve_padded([-0.5, 3.0], np.zeros((0, 2)), [], forward)
    assert np.array_equal(out.u, [0.0, 1.0]) and out.feasible and out.active
    # a half-plane u_0 + u_1 >= 1/2 and the face u_0 >= 0 through the origin (a vertex with c = 0)
    out = solve_padded([-1.0, 0.0], [[1.0, 1.0]], [0.5], forward)
    np.testing.assert_allclose(out.u, [0.0, 0.5], atol=1e-12)
    # a cone u_1 - ||u|| / 2 >= 0.3 and the same face: u = (0, 0.6)
    out = solve_padded([-1.0, 0.0], [[0.0, 1.0]], [0.3], forward, [0.5])
    np.testing.assert_allclose(out.u, [0.0, 0.6], atol=1e-9)
    # a cone with its apex on the face, u_0 - ||u|| / 2 >= 0, u_nom in its polar cone: u = 0
    out = solve_padded([-1.0, -0.2], [[1.0, 0.0]], [0.0], forward, [0.5])
    np.testing.assert_allclose(out.u, [0.0, 0.0], atol=1e-12)
    assert out.feasible
    # ... and out of it: the projection on the boundary ray at 60 degrees
    e = np.array([0.5, np.sqrt(0.75)])
    out = solve_padded([-1.0, 1.0], [[1.0, 0.0]], [0.0], forward, [0.5])
    np.testing.assert_allclose(out.u, (e @ [-1.0, 1.0]) * e, atol=1e-9)
    # a box excluding u = 0 (0.2 <= u_0 <= 1) and a row u_0 <= 0.1: least violating u_0 = 0.2
    out = solve_padded([0.0, 0.5], [[-1.0, 0.0]], [-0.1], [[0.2, -1.0], [1.0, 1.0]])
    assert not out.feasible and out.converged
    np.testing.assert_allclose([out.u[0], out.violation], [0.2, 0.1], atol=1e-9)
    # a pinned axis (hi_1 < lo_1: u_1 = lo_1 = 0.3) and a row u_0 >= u_1
    out = solve_padded([-1.0, 0.0], [[1.0, -1.0]], [0.0], [[-1.0, 0.3], [1.0, -5.0]])
    np.testing.assert_allclose(out.u, [0.3, 0.3], atol=1e-12)
    assert in_box(np.asarray(out.u), [[-1.0, 0.3], [1.0, -5.0]])


def test_conservative_bound_is_the_largest_norm_in_the_box():
    """``norm_bound="conservative"`` is the exact QP with c shifted by b times the largest
    ||u|| over the box, the norm of the per-axis largest |bound|."""
    rng = np.random.default_rng(41)
    for n in range(60):
        inst = random_instance(rng, cone=True, k_max=K_SMALL)
        inst["v"] = _random_box(rng, inst["v"], LO_KINDS[n % 3])
        lo, hi = box_bounds(inst["v"])
        r = np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi)))
        shifted = dict(inst, c=inst["c"] + inst["b"] * r, b=0 * inst["b"])
        out = filter_small_conservative(*filter_args(inst))
        out_shifted = filter_small(*filter_args(shifted))
        assert out.feasible == out_shifted.feasible
        if out.feasible:
            np.testing.assert_allclose(out.u, out_shifted.u, rtol=0, atol=1e-12)
            assert np.all(row_slack(np.asarray(out.u), *live_rows(inst)) >= -1e-9)  # sound
