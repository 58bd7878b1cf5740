"""Safety filter vs independent solvers (quadprog QP, clarabel SOCP) and its invariants. The
instances, reference solvers, checks and jitted filters are tests/helpers/filter_problems.py's
(shared with tests/test_filter_box.py). Costs about 2 min by default on 2 cores, most of it
compiles; the two path-agreement checks (~65 s) are ``slow`` (CI runs them)."""

import functools
import math

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from helpers.filter_problems import (  # noqa: E402
    K_ALL,
    K_MAX,
    K_SMALL,
    N_GRAD,
    N_INSTANCES,
    TARGET,
    as_float32,
    batched_filter,
    batched_grads,
    batched_grads_half_planes,
    batched_half_planes,
    batched_losses,
    check_contract,
    check_least_violating,
    clustered_instances,
    compare_with_reference,
    extreme_instance,
    filter_args,
    filter_small,
    filter_small_conservative,
    half_planes,
    half_planes_small,
    live_rows,
    magnitude,
    padded,
    qp_reference,
    random_instance,
    references,
    row_slack,
    run_all_rows,
    run_batch,
    solve_padded,
    stack_instances,
    vector,
)
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from calm_jax.model.filter.qp import FilterResult, constraint_slack, safety_filter  # noqa: E402
from calm_jax.run.bench import obstacle_instances  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Cross-checks against independent solvers.


def test_half_planes_match_quadprog():
    rng = np.random.default_rng(0)
    instances = [random_instance(rng, cone=False) for _ in range(N_INSTANCES)]
    out = run_batch(stack_instances(instances))
    _, worst_du, worst_slack, n_compared, n_robust, disagree = compare_with_reference(
        instances, out, *references(cone=False))
    print(
        f"\nb=0: {n_compared} compared, max |u - u_qp| = {worst_du:.2e}, min slack = "
        f"{worst_slack:.2e}, {n_robust} robust flags, {len(disagree)} disagreements"
    )
    assert n_compared > N_INSTANCES // 3
    assert worst_du <= 1e-9  # exact closed forms (measured 7.7e-15)
    assert worst_slack >= -1e-9
    assert not disagree


@pytest.mark.slow  # (about 36 s: three compiles of its own; CI runs -m slow)
def test_half_plane_and_cone_paths_agree():
    """The half-plane path (``b = None``: rounds along the rows' lines; run_batch's for these
    instances) and the cone path (the same rows, ``b = 0`` given) return the same flags and
    optimum (1e-9 in float64); in float32 the half-plane optimum is within 1e-5 of quadprog's;
    and on the generic instances of the finite-difference test both paths have the same
    gradients. (About 30 s in the suite: three compiles of its own and the first of the cone
    program at K_MAX rows.)"""
    rng = np.random.default_rng(0)  # test_half_planes_match_quadprog's instances
    instances = [random_instance(rng, cone=False) for _ in range(N_INSTANCES)]
    batch = stack_instances(instances)
    assert half_planes(batch)
    half = run_batch(batch)
    cone = jax.tree.map(np.asarray, batched_filter(*filter_args(batch)))
    np.testing.assert_array_equal(half.feasible, cone.feasible)
    # (degenerate rows can keep a min-max working set from concluding in 16 rounds: measured
    # 1 of the 2000 here, the cone path's working sets of 4 rows 3)
    assert half.converged.mean() >= 0.999
    ok = half.feasible & half.converged & cone.converged
    np.testing.assert_allclose(half.u[ok], cone.u[ok], rtol=0, atol=1e-9)

    f32 = jax.tree.map(np.asarray, batched_half_planes(*filter_args(batch, np.float32)))
    rel_du = []
    for n in np.flatnonzero(f32.feasible):
        G, c, _ = live_rows(instances[n])
        u_ref = qp_reference(instances[n]["u_nom"], G, c, instances[n]["v"])
        if u_ref is not None:
            rel_du.append(np.linalg.norm(f32.u[n] - u_ref) / (1.0 + np.linalg.norm(u_ref)))
    print(f"\nfloat32 half-plane path: {len(rel_du)} compared with quadprog, max relative "
          f"|u - u_qp| {max(rel_du):.1e}")
    assert len(rel_du) > N_INSTANCES // 3 and max(rel_du) <= 1e-5  # (measured 5.1e-7)

    rng = np.random.default_rng(8)  # test_gradients_match_finite_differences's half-planes
    grads = stack_instances([random_instance(rng, False, k_max=K_SMALL, degenerate=False)
                             for _ in range(N_GRAD)])
    (d_unom, d_G, d_c, _), feasible = batched_grads(*filter_args(grads))
    (h_unom, h_G, h_c), _ = batched_grads_half_planes(*filter_args(grads))
    live = np.asarray(feasible)
    assert live.mean() > 0.3
    for d, h in ((d_unom, h_unom), (d_G, h_G), (d_c, h_c)):
        np.testing.assert_allclose(np.asarray(h)[live], np.asarray(d)[live], rtol=1e-6,
                                   atol=1e-9)


def test_two_half_planes_in_one_round_match_the_references():
    """At K = 2 half-plane rows (at most the working set) both phases run one round with no
    loop: the optimum is quadprog's, the flags agree, and infeasible instances get the exact
    least-violating input. (One loop-free compile, about 5 s.)"""
    rng = np.random.default_rng(21)
    instances = [random_instance(rng, cone=False, k_max=2) for _ in range(1000)]
    out = run_batch(stack_instances(instances))
    _, worst_du, worst_slack, n_compared, _, disagree = compare_with_reference(
        instances, out, *references(cone=False))
    n_infeasible, minmax_gap = check_least_violating(instances, out)
    assert out.converged.all() and out.rounds.max() <= 2  # (one round per phase)
    assert n_compared > 300 and n_infeasible > 40  # (about 6 % infeasible)
    assert worst_du <= 1e-9 and worst_slack >= -1e-9 and not disagree
    assert minmax_gap <= 1e-9


def test_cones_match_clarabel():
    rng = np.random.default_rng(1)
    instances = [random_instance(rng, cone=True) for _ in range(N_INSTANCES)]
    out = run_batch(stack_instances(instances))
    worst_gap, _, worst_slack, n_compared, n_robust, disagree = compare_with_reference(
        instances, out, *references(cone=True))
    print(
        f"\nb>0: {n_compared} compared, max cost gap = {worst_gap:.2e}, min slack = "
        f"{worst_slack:.2e}, {n_robust} robust flags, {len(disagree)} disagreements"
    )
    assert n_compared > N_INSTANCES // 3
    assert worst_gap <= 1e-8  # clarabel solves to 1e-11 (measured 3.1e-11)
    assert worst_slack >= -1e-9
    assert not disagree


# ---------------------------------------------------------------------------------------------
# Properties on small instances (one compile per configuration, shared across examples).


@settings(max_examples=150, deadline=None)
@given(extreme_instance())
def test_finite_and_truthful_for_extreme_inputs(inst):
    check_contract(filter_small(*filter_args(inst)), inst, rtol=1e-10)


@settings(max_examples=100, deadline=None)
@given(extreme_instance())
def test_half_plane_path_finite_and_truthful_for_extreme_inputs(inst):
    """The half-plane path (``b = None``) on the same extreme values. (One compile, about 3 s.)"""
    inst = dict(inst, b=np.zeros_like(inst["b"]))
    check_contract(half_planes_small(*filter_args(inst)), inst, rtol=1e-10)


@settings(max_examples=80, deadline=None)
@given(extreme_instance())
def test_finite_and_truthful_in_float32(inst):
    inst32 = as_float32(inst)
    out = filter_small(*filter_args(inst32, np.float32))  # a second compile, for float32
    assert out.u.dtype == jnp.float32 and out.violation.dtype == jnp.float32
    check_contract(out, inst32, rtol=1e-6)


@settings(max_examples=100, deadline=None)
@given(
    u_nom=vector(2),
    v=magnitude(signed=False).filter(lambda x: x > 0),
    seed=st.integers(0, 2**32 - 1),
)
def test_unconstrained_returns_clipped_nominal(u_nom, v, seed):
    rng = np.random.default_rng(seed)
    garbage = dict(
        G=1e6 * rng.normal(size=(K_SMALL, 2)),
        c=1e6 * rng.normal(size=K_SMALL),
        b=1e6 * np.abs(rng.normal(size=K_SMALL)),
    )
    inst = dict(u_nom=u_nom, mask=np.zeros(K_SMALL, bool), v=v, **garbage)
    out = filter_small(*filter_args(inst))
    expected = np.clip(u_nom, -v, v)
    np.testing.assert_allclose(out.u, expected, rtol=1e-12, atol=1e-12 * v)
    assert out.feasible and out.violation == 0
    step = np.linalg.norm(expected - u_nom)
    assert bool(out.active) == (step > 1e-9 * (1 + np.linalg.norm(u_nom)))


def test_masked_rows_are_inert():
    rng = np.random.default_rng(2)
    drop_row = jax.jit(lambda u, G, c, b, m, v: safety_filter(u, G[:-1], c[:-1], v, b[:-1]))
    for n in range(100):
        inst = random_instance(rng, cone=n % 2 == 1, k_max=K_SMALL)
        inst["mask"] = np.ones(K_SMALL, bool)
        inst["mask"][-1] = False
        out = filter_small(*filter_args(inst))
        other = {k: np.copy(x) for k, x in inst.items()}
        other["G"][-1], other["c"][-1], other["b"][-1] = (-3e7, 2e7), 1e9, 5.0
        out_other = filter_small(*filter_args(other))
        np.testing.assert_array_equal(out.u, out_other.u)  # bit-identical
        assert out.feasible == out_other.feasible
        out_dropped = drop_row(*filter_args(inst))
        assert out.feasible == out_dropped.feasible
        if out.feasible:
            cost = np.sum((out.u - inst["u_nom"]) ** 2)
            cost_dropped = np.sum((out_dropped.u - inst["u_nom"]) ** 2)
            assert abs(cost - cost_dropped) <= 1e-9


@pytest.mark.slow  # (about 29 s: K_ALL rows, pruned and all at once; CI runs -m slow)
def test_working_set_matches_all_rows():
    """The rollout's working set on K_MAX rows (K live obstacle rows, masked garbage after:
    it must not be picked by the pruning either) gives the optimum and the flags of all the
    live rows in one round. (The pruned run has the shape of the quadprog cross-check, the
    all-rows one, on the live rows, run_all_rows's: no compile of their own.)"""
    n, K = N_INSTANCES, K_ALL
    u_nom, G, c, b, v = obstacle_instances(K, n, near_max=4, seed=3)  # calm_jax.run.bench's
    rng = np.random.default_rng(1003)
    pad = K_MAX - K
    batch = dict(
        u_nom=u_nom,
        G=np.concatenate([G, 1e6 * rng.normal(size=(n, pad, 2))], 1),
        c=np.concatenate([c, -1e6 * rng.random((n, pad))], 1),
        b=np.concatenate([b, np.zeros((n, pad))], 1),
        mask=np.arange(K_MAX) < K,
        v=v,
    )
    batch["mask"] = np.broadcast_to(batch["mask"], (n, K_MAX))
    for cone in (False, True):
        if not cone:
            batch["b"] = 0 * batch["b"]
        else:
            batch["b"][:, :K] = b
        out_pruned = run_batch(batch)  # the rollout's working set
        out_full = run_all_rows(batch)  # all K live rows in one round (working_set=None)
        assert out_pruned.converged.all() and out_full.converged.all()
        np.testing.assert_array_equal(out_full.feasible, out_pruned.feasible)
        cost_full = np.sum((out_full.u - u_nom) ** 2, -1)
        cost_pruned = np.sum((out_pruned.u - u_nom) ** 2, -1)
        ok = out_full.feasible
        assert ok.mean() > 0.5
        np.testing.assert_allclose(cost_pruned[ok], cost_full[ok], rtol=0, atol=1e-9)
        np.testing.assert_allclose(out_pruned.u[ok], out_full.u[ok], rtol=0, atol=1e-5)


@pytest.mark.parametrize("cone", [False, True])
def test_clustered_instances_match_all_row_references(cone):
    """With the rollout's working set: the optimum equals quadprog / clarabel on ALL rows, the
    feasibility flags agree, and infeasible instances get the exact least-violating input."""
    rng = np.random.default_rng(10 + cone)
    instances = clustered_instances(rng, 250, cone)
    out = run_batch(stack_instances(instances))
    assert out.converged.all()
    worst_gap, _, worst_slack, n_compared, _, disagree = compare_with_reference(
        instances, out, *references(cone))
    n_infeasible, minmax_gap = check_least_violating(instances, out)
    print(f"\nclustered b{'>' if cone else '='}0: {n_compared} feasible compared (cost gap "
          f"{worst_gap:.1e}), {n_infeasible} infeasible (min-max gap {minmax_gap:.1e}), "
          f"rounds mean {out.rounds.mean():.2f} max {out.rounds.max()}")
    assert n_compared > 50 and n_infeasible > 10
    assert worst_gap <= 1e-8 and worst_slack >= -1e-9 and not disagree
    assert minmax_gap <= 1e-8


def test_random_infeasible_instances_get_the_least_violating_input():
    rng = np.random.default_rng(12)
    instances = [random_instance(rng, cone=n % 2 == 1) for n in range(400)]
    out = run_batch(stack_instances(instances))
    checked = [n for n in range(len(instances)) if not out.feasible[n] and out.converged[n]]
    n_infeasible, gap = check_least_violating([instances[n] for n in checked],
                                               jax.tree.map(lambda x: x[checked], out))
    print(f"\nrandom: {n_infeasible} infeasible, min-max gap {gap:.1e}, "
          f"{int((~out.converged).sum())} not converged")
    assert n_infeasible > 100 and gap <= 1e-8
    assert out.converged.mean() >= 0.99  # (degenerate rows: coincident, parallel, zero)


def test_conservative_mode_is_the_exact_qp_with_shifted_c():
    rng = np.random.default_rng(4)
    for _ in range(100):
        inst = random_instance(rng, cone=True, k_max=K_SMALL)
        out = filter_small_conservative(*filter_args(inst))
        shifted = dict(inst, c=inst["c"] + inst["b"] * (math.sqrt(2) * inst["v"]), b=0 * inst["b"])
        out_shifted = filter_small(*filter_args(shifted))
        assert out.feasible == out_shifted.feasible
        if out.feasible:  # (the least-violating input is not unique: compare optima only)
            np.testing.assert_allclose(out.u, out_shifted.u, rtol=0, atol=1e-12)
        G, c, _ = live_rows(shifted)
        u_qp = qp_reference(inst["u_nom"], G, c, inst["v"])
        if u_qp is not None and out.feasible:
            np.testing.assert_allclose(out.u, u_qp, rtol=0, atol=1e-6)
        if out.feasible:  # sound: the conservative u satisfies the exact cone rows
            assert np.all(row_slack(np.asarray(out.u), *live_rows(inst)) >= -1e-9)


# ---------------------------------------------------------------------------------------------
# Known answers, gradients, compilation, argument checks.


def test_known_answers():
    # projection on one half-plane u_0 <= 1
    out = solve_padded([2.0, 0.5], [[-1.0, 0.0]], [-1.0], 1.5)
    np.testing.assert_allclose(out.u, [1.0, 0.5], atol=1e-12)
    assert out.feasible and out.active
    # a feasible nominal input is returned bit-exactly and the filter is not active
    out = solve_padded([0.3, 0.2], [[-1.0, 0.0]], [-1.0], 1.5)
    assert np.array_equal(out.u, [0.3, 0.2]) and not out.active
    # corner of the box, no rows
    out = solve_padded([5.0, -7.0], np.zeros((0, 2)), [], 2.0)
    assert np.array_equal(out.u, [2.0, -2.0]) and out.active
    # vertex of two half-planes u_0 + u_1 <= 1, u_0 - u_1 >= 0.5 from u_nom = (1, 1)
    out = solve_padded([1.0, 1.0], [[-1.0, -1.0], [1.0, -1.0]], [-1.0, 0.5], 3.0)
    np.testing.assert_allclose(out.u, [0.75, 0.25], atol=1e-12)
    # cone with u_nom = 0 (no nominal direction): min ||u|| s.t. u_0 - ||u||/2 >= 1/2 -> (1, 0)
    out = solve_padded([0.0, 0.0], [[1.0, 0.0]], [0.5], 3.0, [0.5])
    np.testing.assert_allclose(out.u, [1.0, 0.0], atol=1e-9)
    # half-plane with u_nom = 0: the projection (the multiplier's Newton step starts at w = 0)
    out = solve_padded([0.0, 0.0], [[1.0, 0.0]], [0.5], 1.0)
    np.testing.assert_allclose(out.u, [0.5, 0.0], atol=1e-12)
    # ... and where u_nom + mu G passes through 0 on the way: u_nom = (-0.5, 0), u_0 >= 0.5
    out = solve_padded([-0.5, 0.0], [[2.0, 0.0]], [1.0], 1.0)
    np.testing.assert_allclose(out.u, [0.5, 0.0], atol=1e-12)
    # disc ||u|| <= 1 (G = 0, b = 1, c = -1): radial projection
    out = solve_padded([3.0, 4.0], [[0.0, 0.0]], [-1.0], 10.0, [1.0])
    np.testing.assert_allclose(out.u, [0.6, 0.8], atol=1e-9)
    # infeasible strip u_0 >= 1, u_0 <= -1: least violating input u_0 = 0, violation 1
    out = solve_padded([0.5, 0.5], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0], 2.0)
    assert not out.feasible
    np.testing.assert_allclose([out.violation, out.u[0]], [1.0, 0.0], atol=1e-9)
    # infeasible beyond the box: u_0 >= 2 with v_max = 1 -> u_0 = 1 (any u_1), violation 1
    out = solve_padded([0.0, 0.5], [[1.0, 0.0]], [2.0], 1.0)
    assert not out.feasible and out.converged
    np.testing.assert_allclose(out.u[0], 1.0, atol=1e-6)
    np.testing.assert_allclose(out.violation, 1.0, atol=1e-9)
    # an all-zero row is satisfied; a zero row with c > 0 is not
    assert solve_padded([0.0, 0.0], [[0.0, 0.0]], [0.0], 1.0).feasible
    assert not solve_padded([0.0, 0.0], [[0.0, 0.0]], [1.0], 1.0).feasible
    assert isinstance(out, FilterResult)


def test_gradients_are_finite_and_right_for_a_projection():
    rng = np.random.default_rng(5)
    insts = [random_instance(rng, cone=n % 2 == 1, k_max=K_SMALL) for n in range(N_GRAD - 3)]
    insts.append(dict(insts[0], u_nom=np.zeros(2), c=np.zeros(K_SMALL)))  # u = 0 optimum
    insts.append(dict(insts[1], G=0 * insts[1]["G"]))  # all-zero gradients
    # one active half-plane g . u >= 1: u = u_nom + (1 - g . u_nom) g / |g|^2
    g, u_nom = np.array([1.0, 2.0]), np.array([0.1, -0.3])
    insts.append(padded(u_nom, [g], [1.0], 10.0))
    (d_unom, d_G, d_c, d_b), _ = batched_grads(*filter_args(stack_instances(insts)))
    for d in (d_unom, d_G, d_c, d_b):
        assert np.all(np.isfinite(d))
    u = u_nom + (1.0 - g @ u_nom) * g / (g @ g)
    dL_du = 2.0 * (u - TARGET) + 1.0
    np.testing.assert_allclose(d_c[-1, 0], dL_du @ g / (g @ g), atol=1e-9)
    np.testing.assert_allclose(d_unom[-1], dL_du - (dL_du @ g) * g / (g @ g), atol=1e-9)
    np.testing.assert_allclose(d_c[-1, 1:], 0.0, atol=0)  # masked rows get no gradient


def test_gradients_match_finite_differences():
    """On generic feasible instances (no coincident rows) the derivative is the one of the
    optimum: closed-form candidates, or the implicit-function derivative at a smooth cone
    optimum. (Finite differences of the filter itself are accurate to ~1e-4; kinks are rare.
    The least-violating input of an infeasible problem has no meaningful derivative.)"""
    rng = np.random.default_rng(8)
    insts = [random_instance(rng, n % 2 == 1, k_max=K_SMALL, degenerate=False)
             for n in range(N_GRAD)]
    batch = stack_instances(insts)
    grads, feasible = batched_grads(*filter_args(batch))
    d_unom, _, d_c, d_b = (np.asarray(d) for d in grads)
    h, ad, fd = 1e-6, [], []
    for key, d in (("u_nom", d_unom), ("c", d_c), ("b", d_b)):
        for j in range(batch[key].shape[1]):
            plus, minus = dict(batch), dict(batch)
            plus[key], minus[key] = batch[key].copy(), batch[key].copy()
            plus[key][:, j] += h
            minus[key][:, j] -= h
            diff = (batched_losses(*filter_args(plus))[0]
                    - batched_losses(*filter_args(minus))[0]) / (2 * h)
            live = np.asarray(feasible) & (batch["mask"][:, j] | (key == "u_nom"))
            ad.append(d[live, j])
            fd.append(np.asarray(diff)[live])
    ad, fd = np.concatenate(ad), np.concatenate(fd)
    err = np.abs(ad - fd) / (1.0 + np.abs(fd))
    print(
        f"\ngrad vs FD: {err.size} entries, median err {np.median(err):.1e}, "
        f"{np.mean(err > 1e-3):.2%} above 1e-3, max {err.max():.1e}"
    )
    assert err.size > 500
    assert np.mean(err > 1e-3) < 0.01
    assert np.median(err) < 1e-6


def test_one_trace_for_equal_shapes():
    traces = []

    def counted(u_nom, G, c, v, b):
        traces.append(1)
        return safety_filter(u_nom, G, c, v, b)

    f = jax.jit(counted)
    rng = np.random.default_rng(6)
    for _ in range(3):
        f(rng.normal(size=2), rng.normal(size=(3, 2)), rng.normal(size=3), 1.0, rng.random(3))
    assert len(traces) == 1


def test_rejects_bad_arguments():
    u, G, c = jnp.zeros(2), jnp.zeros((2, 2)), jnp.zeros(2)
    with pytest.raises(ValueError, match="norm_bound"):
        safety_filter(u, G, c, 1.0, norm_bound="loose")
    for working_set in (2, 2.5, True):
        with pytest.raises(ValueError, match="working_set"):
            safety_filter(u, G, c, 1.0, working_set=working_set)
    with pytest.raises(ValueError, match="max_rounds"):
        safety_filter(u, G, c, 1.0, max_rounds=0)
    with pytest.raises(ValueError, match="expects"):
        safety_filter(u, jnp.zeros((2, 3)), c, 1.0)
    for box in (jnp.ones(2), jnp.ones((2, 3)), jnp.ones((3, 2, 2))):
        with pytest.raises(ValueError, match="box"):
            safety_filter(u, G, c, box)


TOP_N = (1, 2, 5, 12, 30, 40)
"""Key lengths of the top-k property test (one compile per length, k and dtype)."""


def _top_ks(n):
    """The k the top-k property test draws for n keys: 1, 2, n // 2 and n, within 1..n."""
    return sorted({min(max(k, 1), n) for k in (1, 2, n // 2, n)})


@functools.cache
def _top_programs(k):
    """(the filter's ``_top``, ``lax.top_k``'s indices) jitted for k (static), cached: the
    examples of one (n, k, dtype) share one compile."""
    from calm_jax.model.filter.qp import _top

    return jax.jit(lambda key: _top(key, k)), jax.jit(lambda key: jax.lax.top_k(key, k)[1])


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(TOP_N), st.data())
def test_ranked_top_rows_match_lax_top_k(n, data):
    """The filter's rank-based top-k (working sets) picks what lax.top_k picks, ties (lowest
    index first), infinities and NaN (never preferred) included, jitted as in the rollout. (Left
    out, as they only reorder ties: subnormals, which XLA on CPU flushes to zero in
    comparisons, and -0.0, which lax.top_k's sort orders below +0.0 while a comparison finds
    them equal.) n and k are drawn from fixed sets (:data:`TOP_N`, :func:`_top_ks`), the keys
    freely: 18 (n, k) programs per dtype, not one per example."""
    pool = st.sampled_from([0.0, 1.0, -1.0, 0.5, math.inf, -math.inf, math.nan]) | st.floats(
        -1e6, 1e6, allow_nan=False, allow_subnormal=False)
    key = np.array(data.draw(st.lists(pool, min_size=n, max_size=n))) + 0.0  # (-0.0 -> 0.0)
    k = data.draw(st.sampled_from(_top_ks(n)))
    top, top_k = _top_programs(k)
    expected = top_k(jnp.asarray(np.where(np.isnan(key), -np.inf, key)))
    np.testing.assert_array_equal(top(jnp.asarray(key)), expected)
    # float32 keys keep every bit under x64 (the suite's setting): one ulp apart is no tie
    key32 = jnp.asarray(np.where(np.isnan(key), -np.inf, key), jnp.float32)
    np.testing.assert_array_equal(top(key32), top_k(key32))


def test_top_rows_order_float32_keys_one_ulp_apart():
    from calm_jax.model.filter.qp import _top

    key = np.full(12, 1.0, np.float32)
    key[7] = np.nextafter(np.float32(1.0), np.float32(2.0))
    key[3] = np.nextafter(np.float32(1.0), np.float32(0.0))
    np.testing.assert_array_equal(_top(jnp.asarray(key), 12),
                                  [7, 0, 1, 2, 4, 5, 6, 8, 9, 10, 11, 3])


def test_constraint_slack():
    u = jnp.array([3.0, 4.0])
    G = jnp.array([[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(
        constraint_slack(u, G, jnp.array([1.0, 2.0]), jnp.array([0.5, 0.0])), [-0.5, 6.0]
    )
    np.testing.assert_allclose(constraint_slack(u, G, jnp.zeros(2)), [3.0, 8.0])
