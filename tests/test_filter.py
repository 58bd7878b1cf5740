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

from calm_jax.filter import FilterResult, constraint_slack, safety_filter  # noqa: E402

K_MAX = 30  # every random instance is padded to this many rows (one compile for all K)
N_INSTANCES = 2000
MARGIN = 1e-3  # feasibility is compared only where it is robust to this relative shift


# ---------------------------------------------------------------------------------------------
# Random instances.


def _instance(rng, cone):
    """One random instance, padded to K_MAX rows with masked garbage.

    Returns dict(u_nom (2,), G (K_MAX, 2), c, b, mask (K_MAX,), v ()); the live rows come first.
    """
    K = int(rng.integers(1, K_MAX + 1))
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
    # Degenerate rows.
    if K >= 2 and rng.random() < 0.15:  # coincident rows
        G[1], c[1], b[1] = G[0], c[0], b[0]
    if K >= 3 and rng.random() < 0.15:  # parallel rows
        G[2], c[2] = G[0] * rng.uniform(0.5, 2.0), c[0] * rng.uniform(0.5, 2.0)
    if K >= 4 and rng.random() < 0.15:  # opposite rows (a strip)
        G[3], c[3] = -G[0], -c[0] - rng.uniform(0.0, 1.0) * v * gn[0]
    if rng.random() < 0.1:  # a zero row, inert or infeasible
        k = rng.integers(K)
        G[k], b[k] = 0.0, 0.0
        c[k] = rng.choice([-0.5, 0.0, 0.1])
    if rng.random() < 0.05:  # exactly one active row
        c[0] = G[0] @ u_nom - b[0] * np.linalg.norm(u_nom)
    pad = K_MAX - K
    return dict(
        u_nom=u_nom,
        G=np.concatenate([G, 1e6 * rng.normal(size=(pad, 2))]),
        c=np.concatenate([c, 1e6 * rng.normal(size=pad)]),
        b=np.concatenate([b, 1e6 * np.abs(rng.normal(size=pad))]),
        mask=np.arange(K_MAX) < K,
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
    return MARGIN * inst["v"] * (1.0 + np.linalg.norm(G, axis=1) + b)


# ---------------------------------------------------------------------------------------------
# Reference solvers (numpy, one instance at a time).


def _qp(u_nom, G, c, v):
    """Exact QP min ||u - u_nom||^2 s.t. G u >= c, |u_i| <= v by quadprog; None if infeasible."""
    zero = np.linalg.norm(G, axis=1) == 0
    if np.any(c[zero] > 0):
        return None
    G, c = G[~zero], c[~zero]
    box = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    C = np.concatenate([G, box]).T
    rhs = np.concatenate([c, -v * np.ones(4)])
    try:
        return quadprog.solve_qp(np.eye(2), np.asarray(u_nom, float), C, rhs, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def _socp(u_nom, G, c, b, v):
    """SOCP min ||u - u_nom||^2 s.t. (G_k u - c_k, b_k u) in SOC, |u_i| <= v by clarabel.

    Returns (u, status) with u None unless solved.
    """
    A, rhs, cones = [], [], []
    cone_rows = b > 0
    for k in np.flatnonzero(~cone_rows):
        A.append(-G[k][None]), rhs.append([-c[k]])
    if np.any(~cone_rows):
        cones.append(clarabel.NonnegativeConeT(int(np.sum(~cone_rows))))
    A.append(np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))
    rhs.append(v * np.ones(4))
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


def test_half_planes_match_quadprog():
    rng = np.random.default_rng(0)
    instances = [_instance(rng, cone=False) for _ in range(N_INSTANCES)]
    out = _run_batch(_batch(instances))
    worst_du, worst_slack, n_compared, n_robust, disagree = 0.0, np.inf, 0, 0, []
    for n, inst in enumerate(instances):
        G, c, b = _live(inst)
        u, v = out.u[n], inst["v"]
        assert np.all(np.abs(u) <= v)
        if out.feasible[n]:
            worst_slack = min(worst_slack, _slack(u, G, c, b).min())
        u_qp = _qp(inst["u_nom"], G, c, v)
        if u_qp is not None and out.feasible[n]:
            n_compared += 1
            worst_du = max(worst_du, np.linalg.norm(u - u_qp))
        delta = _margins(inst)
        surely_feasible = _qp(inst["u_nom"], G, c + delta, v * (1 - MARGIN)) is not None
        surely_infeasible = _qp(inst["u_nom"], G, c - delta, v * (1 + MARGIN)) is None
        n_robust += surely_feasible or surely_infeasible
        if (surely_feasible and not out.feasible[n]) or (surely_infeasible and out.feasible[n]):
            disagree.append(n)
    print(
        f"\nb=0: {n_compared} compared, max |u - u_qp| = {worst_du:.2e}, min slack = "
        f"{worst_slack:.2e}, {n_robust} robust flags, {len(disagree)} disagreements"
    )
    assert n_compared > N_INSTANCES // 3
    assert worst_du <= 1e-6
    assert worst_slack >= -1e-9
    assert not disagree
