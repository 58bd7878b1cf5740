"""Safety filter vs independent solvers (quadprog QP, clarabel SOCP) and its invariants."""

import math

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import clarabel  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import quadprog  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from calm_jax.model.filter.qp import FilterResult, constraint_slack, safety_filter  # noqa: E402

K_MAX = 30  # every random instance is padded to this many rows (one compile for all K)
N_INSTANCES = 2000
MARGIN = 1e-3  # feasibility is compared only where it is robust to this relative shift


# ---------------------------------------------------------------------------------------------
# Random instances.


def _instance(rng, cone, k_max=K_MAX, degenerate=True):
    """One random instance, padded to k_max rows with masked garbage; ``degenerate`` adds
    coincident, parallel, opposite and zero rows and boundary cases now and then.

    Returns dict(u_nom (2,), G (k_max, 2), c, b, mask (k_max,), v ()); the live rows come first.
    """
    K = int(rng.integers(1, k_max + 1))
    v = 10 ** rng.uniform(-1.0, 0.5) if rng.random() > 0.05 else 10 ** rng.uniform(-4, -2)
    u_nom = rng.normal(size=2) * v * rng.uniform(0.2, 2.5)
    angles = rng.uniform(0.0, 2 * math.pi, K)
    G = np.stack([np.cos(angles), np.sin(angles)], 1) * rng.uniform(0.2, 3.0, (K, 1))
    gn = np.linalg.norm(G, axis=1)
    b = rng.uniform(0.0, 1.0, K) * gn if cone else np.zeros(K)
    if cone and rng.random() < 0.2:
        b[rng.integers(K)] = gn[0] * rng.uniform(1.0, 2.0)  # b > ||G||: a bounded set or empty
    kind = rng.integers(3)
    if kind == 0:  # lines around a feasible point z, some nearly active there
        z = rng.uniform(-v, v, 2)
        c = G @ z - b * np.linalg.norm(z) - rng.exponential(0.3 * v, K) * gn
    elif kind == 1:  # obstacle-like: c = -gamma h + a, some h < 0 (c > 0 pushes away)
        h = rng.uniform(-0.2, 2.0, K) * v
        c = -rng.uniform(0.5, 5.0, K) * h
    else:  # lines through random points of (a bit more than) the box
        p = rng.uniform(-1.3 * v, 1.3 * v, (K, 2))
        c = np.einsum("ij,ij->i", G, p) - b * np.linalg.norm(p, axis=1)
    if rng.random() < 0.2:  # boundaries passing close to the origin (steep in polar terms)
        near = rng.random(K) < 0.5
        c[near] = rng.choice([-1.0, 1.0], near.sum()) * 10 ** rng.uniform(-7, -1, near.sum()) * v
    p = 1.0 if degenerate else 0.0
    if K >= 2 and rng.random() < 0.15 * p:  # coincident rows
        G[1], c[1], b[1] = G[0], c[0], b[0]
    if K >= 3 and rng.random() < 0.15 * p:  # parallel rows
        G[2], c[2] = G[0] * rng.uniform(0.5, 2.0), c[0] * rng.uniform(0.5, 2.0)
    if K >= 4 and rng.random() < 0.15 * p:  # opposite rows (a strip)
        G[3], c[3] = -G[0], -c[0] - rng.uniform(0.0, 1.0) * v * gn[0]
    if rng.random() < 0.1 * p:  # a zero row, inert or infeasible
        k = rng.integers(K)
        G[k], b[k] = 0.0, 0.0
        c[k] = rng.choice([-0.5, 0.0, 0.1])
    if rng.random() < 0.05 * p:  # u_nom exactly on a boundary
        c[0] = G[0] @ u_nom - b[0] * np.linalg.norm(u_nom)
    pad = k_max - K
    return dict(
        u_nom=u_nom,
        G=np.concatenate([G, 1e6 * rng.normal(size=(pad, 2))]),
        c=np.concatenate([c, 1e6 * rng.normal(size=pad)]),
        b=np.concatenate([b, 1e6 * np.abs(rng.normal(size=pad))]),
        mask=np.arange(k_max) < K,
        v=v,
    )


def _batch(instances):
    return {key: np.stack([inst[key] for inst in instances]) for key in instances[0]}


def _filter_one(u_nom, G, c, b, mask, v):
    return safety_filter(u_nom, G, c, v, b, mask=mask)


_batched_filter = jax.jit(jax.vmap(_filter_one))


def _run_batch(batch):
    out = _batched_filter(*(batch[k] for k in ("u_nom", "G", "c", "b", "mask", "v")))
    return jax.tree.map(np.asarray, out)


def _live(inst):
    m = inst["mask"]
    return inst["G"][m], inst["c"][m], inst["b"][m]


def _margins(inst):
    G, _, b = _live(inst)
    return MARGIN * _box_scale(inst["v"]) * (1.0 + np.linalg.norm(G, axis=1) + b)


# ---------------------------------------------------------------------------------------------
# The input box: a half-width v (the box [-v, v]^2) or a (2, 2) array [lo, hi] of bounds.


def _box_bounds(v):
    """(lo (2,), hi (2,)) of a box argument, as the filter reads it (a negative half-width is
    0; hi_i < lo_i pins the axis to lo_i)."""
    v = np.asarray(v, float)
    if v.shape == ():
        v = max(float(v), 0.0)
        return np.full(2, -v), np.full(2, v)
    return v[0], np.maximum(v[1], v[0])


def _box_scale(v):
    """The largest |bound| of the box (v for a half-width v)."""
    return float(np.max(np.abs(_box_bounds(v))))


def _box_rows(v):
    """The box as rows A u <= r (u_0 <= hi_0, -u_0 <= -lo_0, u_1 <= hi_1, -u_1 <= -lo_1)."""
    lo, hi = _box_bounds(v)
    return (np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
            np.array([hi[0], -lo[0], hi[1], -lo[1]]))


def _scaled_box(v, factor):
    """The box grown (factor > 1) or shrunk (factor < 1): a half-width times factor, bounds
    moved out (in) by (factor - 1) times the largest |bound| (in: at most to the centre)."""
    if np.ndim(v) == 0:
        return v * factor
    lo, hi = _box_bounds(v)
    shift = (factor - 1.0) * _box_scale(v)
    half = np.maximum(0.5 * (hi - lo) + shift, 0.0)
    return np.stack([0.5 * (lo + hi) - half, 0.5 * (lo + hi) + half])


def _in_box(u, v, atol=0.0):
    lo, hi = _box_bounds(v)
    return bool(np.all(u >= lo - atol) and np.all(u <= hi + atol))


# ---------------------------------------------------------------------------------------------
# Reference solvers (numpy, one instance at a time).


def _qp(u_nom, G, c, v):
    """Exact QP min ||u - u_nom||^2 s.t. G u >= c, u in the box v by quadprog; None if
    infeasible."""
    zero = np.linalg.norm(G, axis=1) == 0
    if np.any(c[zero] > 0):
        return None
    G, c = G[~zero], c[~zero]
    box, box_rhs = _box_rows(v)
    C = np.concatenate([G, -box]).T
    rhs = np.concatenate([c, -box_rhs])
    try:
        return quadprog.solve_qp(np.eye(2), np.asarray(u_nom, float), C, rhs, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def _socp(u_nom, G, c, b, v):
    """SOCP min ||u - u_nom||^2 s.t. (G_k u - c_k, b_k u) in SOC, u in the box v by clarabel.

    Returns (u, status) with u None unless solved.
    """
    A, rhs, cones = [], [], []
    cone_rows = b > 0
    for k in np.flatnonzero(~cone_rows):
        A.append(-G[k][None]), rhs.append([-c[k]])
    if np.any(~cone_rows):
        cones.append(clarabel.NonnegativeConeT(int(np.sum(~cone_rows))))
    box, box_rhs = _box_rows(v)
    A.append(box)
    rhs.append(box_rhs)
    cones.append(clarabel.NonnegativeConeT(4))
    for k in np.flatnonzero(cone_rows):  # s = (G u - c, b u) in SOC(3)
        A.append(np.concatenate([-G[k][None], -b[k] * np.eye(2)]))
        rhs.append([-c[k], 0.0, 0.0])
        cones.append(clarabel.SecondOrderConeT(3))
    settings_ = clarabel.DefaultSettings()
    settings_.verbose = False
    settings_.tol_gap_abs = settings_.tol_gap_rel = 1e-11
    settings_.tol_feas = 1e-11
    settings_.tol_ktratio = 1e-9
    solver = clarabel.DefaultSolver(
        sp.csc_matrix(2.0 * np.eye(2)),
        -2.0 * np.asarray(u_nom, float),
        sp.csc_matrix(np.concatenate(A)),
        np.concatenate(rhs).astype(float),
        cones,
        settings_,
    )
    sol = solver.solve()
    solved = sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
    return (np.asarray(sol.x) if solved else None), sol.status


# ---------------------------------------------------------------------------------------------
# Cross-checks against independent solvers.


def _slack(u, G, c, b):
    return G @ u - b * np.linalg.norm(u) - c


def _compare_with_reference(instances, out, solve, infeasible):
    """Check every instance against an independent solver.

    ``solve(u_nom, G, c, b, v)`` -> reference u or None; ``infeasible(u_nom, G, c, b, v)`` ->
    whether the reference proves the instance infeasible. Feasibility flags are compared only
    where they survive a +/- MARGIN shift. -> (worst cost gap, worst |u - u_ref|, worst slack,
    number compared, number of robust flags, disagreeing instance indices).
    """
    worst_gap, worst_du, worst_slack = -np.inf, 0.0, np.inf
    n_compared, n_robust, disagree = 0, 0, []
    for n, inst in enumerate(instances):
        G, c, b = _live(inst)
        u, v, u_nom = out.u[n], inst["v"], inst["u_nom"]
        assert _in_box(u, v)
        if out.feasible[n]:
            worst_slack = min(worst_slack, _slack(u, G, c, b).min())
        u_ref = solve(u_nom, G, c, b, v)
        if u_ref is not None and out.feasible[n]:
            n_compared += 1
            worst_du = max(worst_du, np.linalg.norm(u - u_ref))
            worst_gap = max(worst_gap, np.sum((u - u_nom) ** 2) - np.sum((u_ref - u_nom) ** 2))
        delta = _margins(inst)
        surely_feasible = solve(u_nom, G, c + delta, b, _scaled_box(v, 1 - MARGIN)) is not None
        surely_infeasible = infeasible(u_nom, G, c - delta, b, _scaled_box(v, 1 + MARGIN))
        n_robust += surely_feasible or surely_infeasible
        if (surely_feasible and not out.feasible[n]) or (surely_infeasible and out.feasible[n]):
            disagree.append(n)
    return worst_gap, worst_du, worst_slack, n_compared, n_robust, disagree


def test_half_planes_match_quadprog():
    rng = np.random.default_rng(0)
    instances = [_instance(rng, cone=False) for _ in range(N_INSTANCES)]
    out = _run_batch(_batch(instances))
    _, worst_du, worst_slack, n_compared, n_robust, disagree = _compare_with_reference(
        instances, out, lambda u_nom, G, c, b, v: _qp(u_nom, G, c, v),
        lambda u_nom, G, c, b, v: _qp(u_nom, G, c, v) is None)
    print(
        f"\nb=0: {n_compared} compared, max |u - u_qp| = {worst_du:.2e}, min slack = "
        f"{worst_slack:.2e}, {n_robust} robust flags, {len(disagree)} disagreements"
    )
    assert n_compared > N_INSTANCES // 3
    assert worst_du <= 1e-9  # exact closed forms (measured 7.7e-15)
    assert worst_slack >= -1e-9
    assert not disagree


def test_cones_match_clarabel():
    rng = np.random.default_rng(1)
    instances = [_instance(rng, cone=True) for _ in range(N_INSTANCES)]
    out = _run_batch(_batch(instances))
    worst_gap, _, worst_slack, n_compared, n_robust, disagree = _compare_with_reference(
        instances, out, lambda *args: _socp(*args)[0],
        lambda *args: _socp(*args)[1] == clarabel.SolverStatus.PrimalInfeasible)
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

K_SMALL = 6
_filter_small = jax.jit(_filter_one)
_filter_small_conservative = jax.jit(
    lambda u_nom, G, c, b, mask, v: safety_filter(
        u_nom, G, c, v, b, mask=mask, norm_bound="conservative"
    )
)


def _magnitude(signed=True):
    """Floats with magnitudes 1e-8 .. 1e8 (and zero)."""
    exponent = st.floats(-8.0, 8.0)
    sign = st.sampled_from([-1.0, 1.0] if signed else [1.0])
    return st.one_of(st.just(0.0), st.builds(lambda s, e: s * 10.0**e, sign, exponent))


def _vector(n, signed=True):
    return st.lists(_magnitude(signed), min_size=n, max_size=n).map(np.array)


@st.composite
def _extreme_instance(draw):
    return dict(
        u_nom=draw(_vector(2)),
        G=draw(_vector(2 * K_SMALL)).reshape(K_SMALL, 2),
        c=draw(_vector(K_SMALL)),
        b=draw(_vector(K_SMALL, signed=False)),
        mask=np.array(draw(st.lists(st.booleans(), min_size=K_SMALL, max_size=K_SMALL))),
        v=draw(_magnitude(signed=False).filter(lambda x: x > 0)),
    )


def _args(inst, dtype=np.float64):
    return tuple(
        inst[k] if k == "mask" else np.asarray(inst[k], dtype)
        for k in ("u_nom", "G", "c", "b", "mask", "v")
    )


def _check_contract(out, inst, rtol):
    """Finite outputs, box satisfied, ``feasible`` truthful, ``violation`` consistent."""
    u = np.asarray(out.u, np.float64)
    assert np.all(np.isfinite(u)) and np.isfinite(out.violation)
    assert _in_box(u, np.asarray(np.asarray(inst["v"], u.dtype), np.float64))
    G, c, b = (np.asarray(x, np.float64) for x in _live(inst))
    slack = _slack(u, G, c, b)
    scale = 1 + np.abs(c) + (np.linalg.norm(G, axis=1) + b) * np.linalg.norm(u)
    if out.feasible:
        assert np.all(slack >= -2 * rtol * scale)
        assert out.violation == 0
    else:
        assert out.violation > 0
        # (up to the rounding of the slack itself: the least-violating input can sit where
        # c and G u nearly cancel, e.g. a violation of 1e-4 from 10 - 1e5 u_1 in float32)
        eps = 1e-6 if rtol > 1e-8 else 1e-15
        assert np.isclose(out.violation, np.max(-slack), rtol=1e-3 if rtol > 1e-8 else 1e-9,
                          atol=8 * eps * np.max(scale))


@settings(max_examples=150, deadline=None)
@given(_extreme_instance())
def test_finite_and_truthful_for_extreme_inputs(inst):
    _check_contract(_filter_small(*_args(inst)), inst, rtol=1e-10)


@settings(max_examples=80, deadline=None)
@given(_extreme_instance())
def test_finite_and_truthful_in_float32(inst):
    inst32 = {k: (x if k == "mask" else np.asarray(x, np.float32)) for k, x in inst.items()}
    out = _filter_small(*_args(inst32, np.float32))  # a second compile, for float32
    assert out.u.dtype == jnp.float32 and out.violation.dtype == jnp.float32
    _check_contract(out, inst32, rtol=1e-6)


@settings(max_examples=100, deadline=None)
@given(
    u_nom=_vector(2),
    v=_magnitude(signed=False).filter(lambda x: x > 0),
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
    out = _filter_small(*_args(inst))
    expected = np.clip(u_nom, -v, v)
    np.testing.assert_allclose(out.u, expected, rtol=1e-12, atol=1e-12 * v)
    assert out.feasible and out.violation == 0
    step = np.linalg.norm(expected - u_nom)
    assert bool(out.active) == (step > 1e-9 * (1 + np.linalg.norm(u_nom)))


def test_masked_rows_are_inert():
    rng = np.random.default_rng(2)
    drop_row = jax.jit(lambda u, G, c, b, m, v: safety_filter(u, G[:-1], c[:-1], v, b[:-1]))
    for n in range(100):
        inst = _instance(rng, cone=n % 2 == 1, k_max=K_SMALL)
        inst["mask"] = np.ones(K_SMALL, bool)
        inst["mask"][-1] = False
        out = _filter_small(*_args(inst))
        other = {k: np.copy(x) for k, x in inst.items()}
        other["G"][-1], other["c"][-1], other["b"][-1] = (-3e7, 2e7), 1e9, 5.0
        out_other = _filter_small(*_args(other))
        np.testing.assert_array_equal(out.u, out_other.u)  # bit-identical
        assert out.feasible == out_other.feasible
        out_dropped = drop_row(*_args(inst))
        assert out.feasible == out_dropped.feasible
        if out.feasible:
            cost = np.sum((out.u - inst["u_nom"]) ** 2)
            cost_dropped = np.sum((out_dropped.u - inst["u_nom"]) ** 2)
            assert abs(cost - cost_dropped) <= 1e-9


def _obstacle_instances(rng, n, K, n_near_max=4):
    """Robot at the origin among K circular obstacles: up to n_near_max near, the rest far
    enough to be provably inert (their slack lower bound over the box is positive).

    Rows are constraint (6): grad h . u - b ||u|| >= -gamma h + a, with unit gradients.
    """
    v = rng.uniform(0.3, 1.5, n)
    gamma = rng.uniform(1.0, 3.0, (n, 1))
    a = rng.uniform(0.0, 0.3, (n, K))
    b = rng.uniform(0.0, 0.6, (n, K))
    inert_h = (math.sqrt(2) * v[:, None] * (1.0 + b) + a) / gamma  # lb_k >= 0 beyond this h
    near = np.argsort(rng.random((n, K)), 1) < rng.integers(0, n_near_max + 1, (n, 1))
    h = np.where(near, rng.uniform(-0.05, 0.4, (n, K)), inert_h + rng.uniform(0.01, 5.0, (n, K)))
    towards = rng.uniform(0, 2 * math.pi, (n, K))
    grad = -np.stack([np.cos(towards), np.sin(towards)], -1)  # points away from the obstacle
    u_nom = rng.normal(size=(n, 2)) * v[:, None] * 1.5
    return u_nom, grad, -gamma * h + a, b, v


_batched_filter_all_rows = jax.jit(jax.vmap(
    lambda u_nom, G, c, b, mask, v: safety_filter(u_nom, G, c, v, b, mask=mask, working_set=None)))


def test_working_set_matches_all_rows():
    rng = np.random.default_rng(3)
    n, K = N_INSTANCES, 12  # the shape of the cross-checks: _batched_filter compiles once
    u_nom, G, c, b, v = _obstacle_instances(rng, n, K)
    pad = K_MAX - K  # masked garbage rows must not be picked by the pruning either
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
        out_pruned = _run_batch(batch)  # the rollout's working set
        out_full = jax.tree.map(np.asarray, _batched_filter_all_rows(*_args(batch)))
        assert out_pruned.converged.all() and out_full.converged.all()
        np.testing.assert_array_equal(out_full.feasible, out_pruned.feasible)
        cost_full = np.sum((out_full.u - u_nom) ** 2, -1)
        cost_pruned = np.sum((out_pruned.u - u_nom) ** 2, -1)
        ok = out_full.feasible
        assert ok.mean() > 0.5
        np.testing.assert_allclose(cost_pruned[ok], cost_full[ok], rtol=0, atol=1e-9)
        np.testing.assert_allclose(out_pruned.u[ok], out_full.u[ok], rtol=0, atol=1e-5)


K_CLUSTER = 64


def _clustered_instances(rng, n, cone):
    """Held-out instances where many rows are nearly active (DESIGN section 4): a robot at the
    origin in a ring of obstacles at clearances 0.05-0.6 m, or in a channel lined on both sides,
    K in {6, 12, 24, 48, 64}, padded to K_CLUSTER rows; rows (6):
    grad h . u - b ||u|| >= -gamma h + a."""
    out = []
    for m in range(n):
        K = (6, 12, 24, 48, 64)[m % 5]
        v, gamma, eps = rng.uniform(0.5, 1.5), rng.uniform(0.5, 3.0), rng.uniform(0.0, 0.3)
        if rng.random() < 0.5:  # ring
            towards = (np.sort(rng.uniform(0, 2 * np.pi, K)) if rng.random() < 0.5 else
                       np.linspace(0, 2 * np.pi, K, endpoint=False) + rng.normal(0, 0.05, K))
            h = rng.uniform(0.05, 0.6, K)
        else:  # channel of half-width 0.1-0.6 m along a random direction
            th = rng.uniform(0, 2 * np.pi)
            side = np.where(np.arange(K) % 2 == 0, 1.0, -1.0)
            p = np.stack([rng.uniform(-3, 3, K), side * (rng.uniform(0.1, 0.6)
                                                         + rng.uniform(0, 0.3, K))], -1)
            p = p @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
            towards = np.arctan2(p[:, 1], p[:, 0])
            h = np.clip(np.linalg.norm(p, axis=1) * rng.uniform(0.3, 1.0, K), 0.05, 3.0)
        pad = K_CLUSTER - K
        out.append(dict(
            u_nom=rng.normal(size=2) * v * 1.5,
            G=np.concatenate([-np.stack([np.cos(towards), np.sin(towards)], -1),
                              1e6 * rng.normal(size=(pad, 2))]),
            c=np.concatenate([-gamma * h + eps * rng.uniform(0.5, 1.5, K),
                              1e6 * rng.normal(size=pad)]),
            b=np.concatenate([eps * rng.uniform(0.0, 1.0, K) if cone else np.zeros(K),
                              1e6 * np.abs(rng.normal(size=pad))]),
            mask=np.arange(K_CLUSTER) < K, v=v))
    return out


def _minmax_reference(G, c, b, v):
    """``min_{u in the box v} max_k (c_k - G_k u + b_k ||u||)`` by clarabel on the epigraph
    ``(u, t)``: ``(G_k u - c_k + t, b_k u)`` in SOC(3) (a half-plane where b_k = 0)."""
    A, rhs, cones = [], [], []
    lin = b <= 0
    for k in np.flatnonzero(lin):
        A.append(np.concatenate([-G[k], [-1.0]])[None]), rhs.append([-c[k]])
    if lin.any():
        cones.append(clarabel.NonnegativeConeT(int(lin.sum())))
    box, box_rhs = _box_rows(v)
    A.append(np.concatenate([box, np.zeros((4, 1))], 1))
    rhs.append(box_rhs)
    cones.append(clarabel.NonnegativeConeT(4))
    for k in np.flatnonzero(~lin):
        A.append(np.concatenate([np.concatenate([-G[k], [-1.0]])[None],
                                 np.concatenate([-b[k] * np.eye(2), np.zeros((2, 1))], 1)]))
        rhs.append([-c[k], 0.0, 0.0])
        cones.append(clarabel.SecondOrderConeT(3))
    settings_ = clarabel.DefaultSettings()
    settings_.verbose = False
    settings_.tol_gap_abs = settings_.tol_gap_rel = settings_.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(sp.csc_matrix((3, 3)), np.array([0.0, 0.0, 1.0]),
                                 sp.csc_matrix(np.concatenate(A)),
                                 np.concatenate(rhs).astype(float), cones, settings_).solve()
    assert sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
    return sol.obj_val


def _check_least_violating(instances, out):
    """Every infeasible instance: ``u`` minimises the worst raw violation (clarabel's epigraph
    optimum) -> (number checked, worst gap)."""
    gaps = [out.violation[n] - _minmax_reference(*_live(inst), inst["v"])
            for n, inst in enumerate(instances) if not out.feasible[n]]
    return len(gaps), max(np.abs(gaps), default=0.0)


@pytest.mark.parametrize("cone", [False, True])
def test_clustered_instances_match_all_row_references(cone):
    """With the rollout's working set: the optimum equals quadprog / clarabel on ALL rows, the
    feasibility flags agree, and infeasible instances get the exact least-violating input."""
    rng = np.random.default_rng(10 + cone)
    instances = _clustered_instances(rng, 250, cone)
    out = _run_batch(_batch(instances))
    assert out.converged.all()
    ref = ((lambda u_nom, G, c, b, v: _socp(u_nom, G, c, b, v)[0]) if cone else
           (lambda u_nom, G, c, b, v: _qp(u_nom, G, c, v)))
    worst_gap, _, worst_slack, n_compared, _, disagree = _compare_with_reference(
        instances, out, ref,
        (lambda *a: _socp(*a)[1] == clarabel.SolverStatus.PrimalInfeasible) if cone else
        (lambda u_nom, G, c, b, v: _qp(u_nom, G, c, v) is None))
    n_infeasible, minmax_gap = _check_least_violating(instances, out)
    print(f"\nclustered b{'>' if cone else '='}0: {n_compared} feasible compared (cost gap "
          f"{worst_gap:.1e}), {n_infeasible} infeasible (min-max gap {minmax_gap:.1e}), "
          f"rounds mean {out.rounds.mean():.2f} max {out.rounds.max()}")
    assert n_compared > 50 and n_infeasible > 10
    assert worst_gap <= 1e-8 and worst_slack >= -1e-9 and not disagree
    assert minmax_gap <= 1e-8


def test_random_infeasible_instances_get_the_least_violating_input():
    rng = np.random.default_rng(12)
    instances = [_instance(rng, cone=n % 2 == 1) for n in range(400)]
    out = _run_batch(_batch(instances))
    checked = [n for n in range(len(instances)) if not out.feasible[n] and out.converged[n]]
    n_infeasible, gap = _check_least_violating([instances[n] for n in checked],
                                               jax.tree.map(lambda x: x[checked], out))
    print(f"\nrandom: {n_infeasible} infeasible, min-max gap {gap:.1e}, "
          f"{int((~out.converged).sum())} not converged")
    assert n_infeasible > 100 and gap <= 1e-8
    assert out.converged.mean() >= 0.99  # (degenerate rows: coincident, parallel, zero)


def test_conservative_mode_is_the_exact_qp_with_shifted_c():
    rng = np.random.default_rng(4)
    for _ in range(100):
        inst = _instance(rng, cone=True, k_max=K_SMALL)
        out = _filter_small_conservative(*_args(inst))
        shifted = dict(inst, c=inst["c"] + inst["b"] * (math.sqrt(2) * inst["v"]), b=0 * inst["b"])
        out_shifted = _filter_small(*_args(shifted))
        assert out.feasible == out_shifted.feasible
        if out.feasible:  # (the least-violating input is not unique: compare optima only)
            np.testing.assert_allclose(out.u, out_shifted.u, rtol=0, atol=1e-12)
        G, c, _ = _live(shifted)
        u_qp = _qp(inst["u_nom"], G, c, inst["v"])
        if u_qp is not None and out.feasible:
            np.testing.assert_allclose(out.u, u_qp, rtol=0, atol=1e-6)
        if out.feasible:  # sound: the conservative u satisfies the exact cone rows
            assert np.all(_slack(np.asarray(out.u), *_live(inst)) >= -1e-9)


# ---------------------------------------------------------------------------------------------
# Known answers, gradients, compilation, argument checks.


def _padded(u_nom, G, c, v, b=None):
    """A K_SMALL-row instance: the given rows first, then masked garbage."""
    G, c = np.reshape(np.asarray(G, float), (-1, 2)), np.asarray(c, float)
    K = c.shape[0]
    b = np.zeros(K) if b is None else np.asarray(b, float)
    pad = K_SMALL - K
    return dict(
        u_nom=np.asarray(u_nom, float),
        G=np.concatenate([G, np.full((pad, 2), 7e5)]),
        c=np.concatenate([c, np.full(pad, 3e5)]),
        b=np.concatenate([b, np.full(pad, 1e5)]),
        mask=np.arange(K_SMALL) < K,
        v=np.asarray(v, float),
    )


def _solve(*problem):
    return _filter_small(*_args(_padded(*problem)))


def test_known_answers():
    # projection on one half-plane u_0 <= 1
    out = _solve([2.0, 0.5], [[-1.0, 0.0]], [-1.0], 1.5)
    np.testing.assert_allclose(out.u, [1.0, 0.5], atol=1e-12)
    assert out.feasible and out.active
    # a feasible nominal input is returned bit-exactly and the filter is not active
    out = _solve([0.3, 0.2], [[-1.0, 0.0]], [-1.0], 1.5)
    assert np.array_equal(out.u, [0.3, 0.2]) and not out.active
    # corner of the box, no rows
    out = _solve([5.0, -7.0], np.zeros((0, 2)), [], 2.0)
    assert np.array_equal(out.u, [2.0, -2.0]) and out.active
    # vertex of two half-planes u_0 + u_1 <= 1, u_0 - u_1 >= 0.5 from u_nom = (1, 1)
    out = _solve([1.0, 1.0], [[-1.0, -1.0], [1.0, -1.0]], [-1.0, 0.5], 3.0)
    np.testing.assert_allclose(out.u, [0.75, 0.25], atol=1e-12)
    # cone with u_nom = 0 (no nominal direction): min ||u|| s.t. u_0 - ||u||/2 >= 1/2 -> (1, 0)
    out = _solve([0.0, 0.0], [[1.0, 0.0]], [0.5], 3.0, [0.5])
    np.testing.assert_allclose(out.u, [1.0, 0.0], atol=1e-9)
    # half-plane with u_nom = 0: the projection (the multiplier's Newton step starts at w = 0)
    out = _solve([0.0, 0.0], [[1.0, 0.0]], [0.5], 1.0)
    np.testing.assert_allclose(out.u, [0.5, 0.0], atol=1e-12)
    # ... and where u_nom + mu G passes through 0 on the way: u_nom = (-0.5, 0), u_0 >= 0.5
    out = _solve([-0.5, 0.0], [[2.0, 0.0]], [1.0], 1.0)
    np.testing.assert_allclose(out.u, [0.5, 0.0], atol=1e-12)
    # disc ||u|| <= 1 (G = 0, b = 1, c = -1): radial projection
    out = _solve([3.0, 4.0], [[0.0, 0.0]], [-1.0], 10.0, [1.0])
    np.testing.assert_allclose(out.u, [0.6, 0.8], atol=1e-9)
    # infeasible strip u_0 >= 1, u_0 <= -1: least violating input u_0 = 0, violation 1
    out = _solve([0.5, 0.5], [[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0], 2.0)
    assert not out.feasible
    np.testing.assert_allclose([out.violation, out.u[0]], [1.0, 0.0], atol=1e-9)
    # infeasible beyond the box: u_0 >= 2 with v_max = 1 -> u_0 = 1 (any u_1), violation 1
    out = _solve([0.0, 0.5], [[1.0, 0.0]], [2.0], 1.0)
    assert not out.feasible and out.converged
    np.testing.assert_allclose(out.u[0], 1.0, atol=1e-6)
    np.testing.assert_allclose(out.violation, 1.0, atol=1e-9)
    # an all-zero row is satisfied; a zero row with c > 0 is not
    assert _solve([0.0, 0.0], [[0.0, 0.0]], [0.0], 1.0).feasible
    assert not _solve([0.0, 0.0], [[0.0, 0.0]], [1.0], 1.0).feasible
    assert isinstance(out, FilterResult)


_TARGET = np.array([0.3, -0.2])


def _loss(u_nom, G, c, b, mask, v):
    out = safety_filter(u_nom, G, c, v, b, mask=mask)
    return jnp.sum((out.u - _TARGET) ** 2) + jnp.sum(out.u), out.feasible


_grads = jax.jit(jax.vmap(jax.grad(_loss, argnums=(0, 1, 2, 3), has_aux=True)))
N_GRAD = 128  # batch size of every _grads call (one compile)


def test_gradients_are_finite_and_right_for_a_projection():
    rng = np.random.default_rng(5)
    insts = [_instance(rng, cone=n % 2 == 1, k_max=K_SMALL) for n in range(N_GRAD - 3)]
    insts.append(dict(insts[0], u_nom=np.zeros(2), c=np.zeros(K_SMALL)))  # u = 0 optimum
    insts.append(dict(insts[1], G=0 * insts[1]["G"]))  # all-zero gradients
    # one active half-plane g . u >= 1: u = u_nom + (1 - g . u_nom) g / |g|^2
    g, u_nom = np.array([1.0, 2.0]), np.array([0.1, -0.3])
    insts.append(_padded(u_nom, [g], [1.0], 10.0))
    (d_unom, d_G, d_c, d_b), _ = _grads(*_args(_batch(insts)))
    for d in (d_unom, d_G, d_c, d_b):
        assert np.all(np.isfinite(d))
    u = u_nom + (1.0 - g @ u_nom) * g / (g @ g)
    dL_du = 2.0 * (u - _TARGET) + 1.0
    np.testing.assert_allclose(d_c[-1, 0], dL_du @ g / (g @ g), atol=1e-9)
    np.testing.assert_allclose(d_unom[-1], dL_du - (dL_du @ g) * g / (g @ g), atol=1e-9)
    np.testing.assert_allclose(d_c[-1, 1:], 0.0, atol=0)  # masked rows get no gradient


_losses = jax.jit(jax.vmap(_loss))


def test_gradients_match_finite_differences():
    """On generic feasible instances (no coincident rows) the derivative is the one of the
    optimum: closed-form candidates, or the implicit-function derivative at a smooth cone
    optimum. (Finite differences of the filter itself are accurate to ~1e-4; kinks are rare.
    The least-violating input of an infeasible problem has no meaningful derivative.)"""
    rng = np.random.default_rng(8)
    insts = [_instance(rng, n % 2 == 1, k_max=K_SMALL, degenerate=False) for n in range(N_GRAD)]
    batch = _batch(insts)
    grads, feasible = _grads(*_args(batch))
    d_unom, _, d_c, d_b = (np.asarray(d) for d in grads)
    h, ad, fd = 1e-6, [], []
    for key, d in (("u_nom", d_unom), ("c", d_c), ("b", d_b)):
        for j in range(batch[key].shape[1]):
            plus, minus = dict(batch), dict(batch)
            plus[key], minus[key] = batch[key].copy(), batch[key].copy()
            plus[key][:, j] += h
            minus[key][:, j] -= h
            diff = (_losses(*_args(plus))[0] - _losses(*_args(minus))[0]) / (2 * h)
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


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.data())
def test_ranked_top_rows_match_lax_top_k(n, data):
    """The filter's rank-based top-k (working sets) picks what lax.top_k picks, ties (lowest
    index first), infinities and NaN (never preferred) included. (Left out, as they only
    reorder ties: subnormals, which XLA on CPU flushes to zero in comparisons, and -0.0, which
    lax.top_k's sort orders below +0.0 while a comparison finds them equal.)"""
    from calm_jax.model.filter.qp import _top

    pool = st.sampled_from([0.0, 1.0, -1.0, 0.5, math.inf, -math.inf, math.nan]) | st.floats(
        -1e6, 1e6, allow_nan=False, allow_subnormal=False)
    key = np.array(data.draw(st.lists(pool, min_size=n, max_size=n))) + 0.0  # (-0.0 -> 0.0)
    k = data.draw(st.integers(1, n))
    expected = jax.lax.top_k(jnp.asarray(np.where(np.isnan(key), -np.inf, key)), k)[1]
    np.testing.assert_array_equal(_top(jnp.asarray(key), k), expected)
    # float32 keys keep every bit under x64 (the suite's setting): one ulp apart is no tie
    key32 = jnp.asarray(np.where(np.isnan(key), -np.inf, key), jnp.float32)
    np.testing.assert_array_equal(_top(key32, k), jax.lax.top_k(key32, k)[1])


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


@pytest.mark.slow
def test_timing_report():
    """Time of one jitted vmapped call on 1024 instances (printed, not asserted)."""
    import time

    rng = np.random.default_rng(7)
    for K in (2, 8, 30):
        u_nom, G, c, b, v = _obstacle_instances(rng, 1024, K)
        f = jax.jit(jax.vmap(lambda *a: safety_filter(*a[:4], a[4])))
        jax.block_until_ready(f(u_nom, G, c, v, b))
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            jax.block_until_ready(f(u_nom, G, c, v, b))
            times.append(time.perf_counter() - t0)
        print(f"\nK={K}, working set 4, 1024 instances: {1e3 * np.median(times):.1f} ms")
