"""Safety-filter problems for tests/test_filter.py and tests/test_filter_box.py, defined once:
random instances, the independent reference solvers (quadprog QP, clarabel SOCP and min-max),
the checks against them, and the module-level jitted filters both files call (one compile per
shape in a process, whichever file calls first).

An *instance* is a dict of numpy arrays: ``u_nom`` (2,), ``G`` (K, 2), ``c`` (K,), ``b`` (K,),
``mask`` (K,) bool (live rows first, the rest masked garbage), ``v`` the input box: ``()`` a
half-width (the box ``[-v, v]^2``) or ``(2, 2)`` ``[lo, hi]``. A *batch* is the same dict with
a leading instance axis (:func:`stack_instances`)."""

import math

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import clarabel  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import quadprog  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from calm_jax.model.filter.qp import safety_filter  # noqa: E402

K_MAX = 30
"""Rows of every random instance (:func:`random_instance`): one compile for all K."""
N_INSTANCES = 2000
"""Instances of the large cross-checks (test_filter's quadprog / clarabel runs)."""
MARGIN = 1e-3
"""Feasibility is compared only where it is robust to this relative shift."""
K_SMALL = 6
"""Rows of the small instances (property tests, known answers, gradients)."""
N_GRAD = 128
"""Batch size of every :data:`batched_grads` call (one compile)."""
K_CLUSTER = 64
"""Rows of the clustered instances (:func:`clustered_instances`)."""
K_ALL, N_ALL = 12, 400
"""The all-rows runs (:func:`run_all_rows`): K_ALL rows, batches of N_ALL (one compile)."""
FIELDS = ("u_nom", "G", "c", "b", "mask", "v")
"""The filter's arguments, in the order of the jitted filters below."""


# ---------------------------------------------------------------------------------------------
# Random instances.


def random_instance(rng, cone, k_max=K_MAX, degenerate=True):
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


def clustered_instances(rng, n, cone):
    """Held-out instances where many rows are nearly active (docs/design.md, "Filter"): a
    robot at the origin in a ring of obstacles at clearances 0.05-0.6 m, or in a channel lined
    on both sides, K in {6, 12, 24, 48, 64}, padded to K_CLUSTER rows; rows (6):
    grad h . u - b ||u|| >= -gamma h + a. -> n instances (G (K_CLUSTER, 2), v ())."""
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


def magnitude(signed=True):
    """Hypothesis floats with magnitudes 1e-8 .. 1e8 (and zero)."""
    exponent = st.floats(-8.0, 8.0)
    sign = st.sampled_from([-1.0, 1.0] if signed else [1.0])
    return st.one_of(st.just(0.0), st.builds(lambda s, e: s * 10.0**e, sign, exponent))


def vector(n, signed=True):
    """Hypothesis (n,) arrays of :func:`magnitude` floats."""
    return st.lists(magnitude(signed), min_size=n, max_size=n).map(np.array)


@st.composite
def extreme_instance(draw):
    """Hypothesis K_SMALL-row instances, every value of magnitude 1e-8 .. 1e8 or zero, any
    mask; a half-width v > 0."""
    return dict(
        u_nom=draw(vector(2)),
        G=draw(vector(2 * K_SMALL)).reshape(K_SMALL, 2),
        c=draw(vector(K_SMALL)),
        b=draw(vector(K_SMALL, signed=False)),
        mask=np.array(draw(st.lists(st.booleans(), min_size=K_SMALL, max_size=K_SMALL))),
        v=draw(magnitude(signed=False).filter(lambda x: x > 0)),
    )


def padded(u_nom, G, c, v, b=None):
    """A K_SMALL-row instance: the given rows (G (K, 2), c (K,), b (K,) or None: zeros) first,
    then masked garbage."""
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


def as_float32(inst):
    """The instance with every array but the mask in float32."""
    return {k: (x if k == "mask" else np.asarray(x, np.float32)) for k, x in inst.items()}


def stack_instances(instances):
    """A list of instances (equal shapes) -> a batch: each field stacked on a new axis 0."""
    return {key: np.stack([inst[key] for inst in instances]) for key in instances[0]}


def live_rows(inst):
    """(G (K_live, 2), c (K_live,), b (K_live,)): the instance's unmasked rows."""
    m = inst["mask"]
    return inst["G"][m], inst["c"][m], inst["b"][m]


def filter_args(inst, dtype=np.float64):
    """The instance's (or batch's) fields in :data:`FIELDS` order, all but the mask in dtype."""
    return tuple(inst[k] if k == "mask" else np.asarray(inst[k], dtype) for k in FIELDS)


# ---------------------------------------------------------------------------------------------
# The filter, jitted once per process (the same programs for both test files).


def filter_one(u_nom, G, c, b, mask, v):
    """The filter with the rollout's working set on one instance (arguments in FIELDS order)."""
    return safety_filter(u_nom, G, c, v, b, mask=mask)


def half_planes_one(u_nom, G, c, b, mask, v):
    """The filter on half-plane rows (``b = None``: the rounds along the rows' lines) on one
    instance whose ``b`` is zero."""
    return safety_filter(u_nom, G, c, v, None, mask=mask)


batched_filter = jax.jit(jax.vmap(filter_one))
"""The rollout's filter on a batch (N, K, ...) -> FilterResult with a leading N."""
batched_filter_all_rows = jax.jit(jax.vmap(
    lambda u_nom, G, c, b, mask, v: safety_filter(u_nom, G, c, v, b, mask=mask, working_set=None)))
"""The filter with all rows in one round (working_set=None) on a batch."""
half_planes_small = jax.jit(half_planes_one)
""":func:`half_planes_one` on one K_SMALL-row instance."""
batched_half_planes = jax.jit(jax.vmap(half_planes_one))
""":func:`half_planes_one` on a batch."""
batched_half_planes_all_rows = jax.jit(jax.vmap(
    lambda u_nom, G, c, b, mask, v: safety_filter(u_nom, G, c, v, None, mask=mask,
                                                  working_set=None)))
"""The same with all rows in one round."""


def half_planes(batch):
    """Whether every live row of ``batch`` has ``b = 0`` (masked rows hold garbage):
    :func:`run_batch` and :func:`run_all_rows` then pass ``b = None``, the filter's half-plane
    path (the cone path solves the same problems; tests/test_filter.py's
    ``test_half_plane_and_cone_paths_agree`` compares them)."""
    return not np.any(np.where(batch["mask"], batch["b"], 0.0))
filter_small = jax.jit(filter_one)
"""The filter on one instance (a K_SMALL-row one in every test: one compile per dtype and box
form)."""
filter_small_conservative = jax.jit(
    lambda u_nom, G, c, b, mask, v: safety_filter(
        u_nom, G, c, v, b, mask=mask, norm_bound="conservative"
    )
)
"""``norm_bound="conservative"`` on one instance."""


def run_batch(batch):
    """:data:`batched_filter` on a batch (:data:`batched_half_planes` if
    :func:`half_planes`) -> FilterResult of numpy arrays."""
    program = batched_half_planes if half_planes(batch) else batched_filter
    out = program(*(batch[k] for k in FIELDS))
    return jax.tree.map(np.asarray, out)


def box_array(v):
    """Half-widths v (N,) -> the same boxes as arrays (N, 2, 2) ``[[-v, -v], [v, v]]``; boxes
    (N, 2, 2) as they are."""
    v = np.asarray(v, float)
    if v.ndim == 3:
        return v
    return v[:, None, None] * np.array([[-1.0, -1.0], [1.0, 1.0]])


def run_all_rows(batch):
    """:data:`batched_filter_all_rows` (:data:`batched_half_planes_all_rows` if
    :func:`half_planes`) on a batch whose rows past K_ALL are masked: the first
    K_ALL rows, the boxes as arrays (:func:`box_array`), in calls of N_ALL instances (the last
    padded with copies of instance 0), so every test's all-rows runs share one program (in
    tests/test_filter_box.py too) -> FilterResult of numpy arrays (N, ...)."""
    assert not batch["mask"][:, K_ALL:].any()
    batch = {k: x[:, :K_ALL] if k in ("G", "c", "b", "mask") else x for k, x in batch.items()}
    batch["v"] = box_array(batch["v"])
    n = batch["u_nom"].shape[0]
    program = batched_half_planes_all_rows if half_planes(batch) else batched_filter_all_rows
    outs = []
    for start in range(0, n, N_ALL):
        idx = np.arange(start, start + N_ALL)
        idx = np.where(idx < n, idx, 0)
        chunk = {k: np.asarray(x)[idx] for k, x in batch.items()}
        outs.append(jax.tree.map(np.asarray, program(*filter_args(chunk))))
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)


# ---------------------------------------------------------------------------------------------
# The input box: a half-width v (the box [-v, v]^2) or a (2, 2) array [lo, hi] of bounds.


def box_bounds(v):
    """(lo (2,), hi (2,)) of a box argument, as the filter reads it (a negative half-width is
    0; hi_i < lo_i pins the axis to lo_i)."""
    v = np.asarray(v, float)
    if v.shape == ():
        v = max(float(v), 0.0)
        return np.full(2, -v), np.full(2, v)
    return v[0], np.maximum(v[1], v[0])


def box_scale(v):
    """The largest |bound| of the box (v for a half-width v)."""
    return float(np.max(np.abs(box_bounds(v))))


def box_rows(v):
    """The box as rows A u <= r (u_0 <= hi_0, -u_0 <= -lo_0, u_1 <= hi_1, -u_1 <= -lo_1):
    -> (A (4, 2), r (4,))."""
    lo, hi = box_bounds(v)
    return (np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
            np.array([hi[0], -lo[0], hi[1], -lo[1]]))


def scaled_box(v, factor):
    """The box grown (factor > 1) or shrunk (factor < 1): a half-width times factor, bounds
    moved out (in) by (factor - 1) times the largest |bound| (in: at most to the centre)."""
    if np.ndim(v) == 0:
        return v * factor
    lo, hi = box_bounds(v)
    shift = (factor - 1.0) * box_scale(v)
    half = np.maximum(0.5 * (hi - lo) + shift, 0.0)
    return np.stack([0.5 * (lo + hi) - half, 0.5 * (lo + hi) + half])


def in_box(u, v, atol=0.0):
    """Whether u (2,) lies in the box v (up to atol)."""
    lo, hi = box_bounds(v)
    return bool(np.all(u >= lo - atol) and np.all(u <= hi + atol))


# ---------------------------------------------------------------------------------------------
# Reference solvers (numpy, one instance at a time; rows G (K, 2), c (K,), b (K,)).


def qp_reference(u_nom, G, c, v):
    """Exact QP min ||u - u_nom||^2 s.t. G u >= c, u in the box v by quadprog -> u (2,), or
    None if infeasible."""
    zero = np.linalg.norm(G, axis=1) == 0
    if np.any(c[zero] > 0):
        return None
    G, c = G[~zero], c[~zero]
    box, box_rhs = box_rows(v)
    C = np.concatenate([G, -box]).T
    rhs = np.concatenate([c, -box_rhs])
    try:
        return quadprog.solve_qp(np.eye(2), np.asarray(u_nom, float), C, rhs, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


def socp_reference(u_nom, G, c, b, v):
    """SOCP min ||u - u_nom||^2 s.t. (G_k u - c_k, b_k u) in SOC, u in the box v by clarabel.

    Returns (u (2,), status) with u None unless solved.
    """
    A, rhs, cones = [], [], []
    cone_rows = b > 0
    for k in np.flatnonzero(~cone_rows):
        A.append(-G[k][None]), rhs.append([-c[k]])
    if np.any(~cone_rows):
        cones.append(clarabel.NonnegativeConeT(int(np.sum(~cone_rows))))
    box, box_rhs = box_rows(v)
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


def references(cone):
    """(solve, infeasible) for :func:`compare_with_reference`: clarabel's SOCP (all rows, the
    box as linear rows), or quadprog for b = 0."""
    if cone:
        return (lambda *a: socp_reference(*a)[0],
                lambda *a: socp_reference(*a)[1] == clarabel.SolverStatus.PrimalInfeasible)
    return (lambda u_nom, G, c, b, v: qp_reference(u_nom, G, c, v),
            lambda u_nom, G, c, b, v: qp_reference(u_nom, G, c, v) is None)


def minmax_reference(G, c, b, v):
    """``min_{u in the box v} max_k (c_k - G_k u + b_k ||u||)`` by clarabel on the epigraph
    ``(u, t)``: ``(G_k u - c_k + t, b_k u)`` in SOC(3) (a half-plane where b_k = 0) -> the
    optimal value."""
    A, rhs, cones = [], [], []
    lin = b <= 0
    for k in np.flatnonzero(lin):
        A.append(np.concatenate([-G[k], [-1.0]])[None]), rhs.append([-c[k]])
    if lin.any():
        cones.append(clarabel.NonnegativeConeT(int(lin.sum())))
    box, box_rhs = box_rows(v)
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


# ---------------------------------------------------------------------------------------------
# Checks.


def row_slack(u, G, c, b):
    """``G u - b ||u|| - c`` (K,) of u (2,): >= 0 where a row holds."""
    return G @ u - b * np.linalg.norm(u) - c


def margins(inst):
    """The shift (K_live,) of c under which a feasibility flag counts as robust."""
    G, _, b = live_rows(inst)
    return MARGIN * box_scale(inst["v"]) * (1.0 + np.linalg.norm(G, axis=1) + b)


def compare_with_reference(instances, out, solve, infeasible):
    """Check every instance against an independent solver.

    ``solve(u_nom, G, c, b, v)`` -> reference u or None; ``infeasible(u_nom, G, c, b, v)`` ->
    whether the reference proves the instance infeasible; ``out`` the filter's batched result
    (numpy). Feasibility flags are compared only where they survive a +/- MARGIN shift. ->
    (worst cost gap, worst |u - u_ref|, worst slack, number compared, number of robust flags,
    disagreeing instance indices).
    """
    worst_gap, worst_du, worst_slack = -np.inf, 0.0, np.inf
    n_compared, n_robust, disagree = 0, 0, []
    for n, inst in enumerate(instances):
        G, c, b = live_rows(inst)
        u, v, u_nom = out.u[n], inst["v"], inst["u_nom"]
        assert in_box(u, v)
        if out.feasible[n]:
            worst_slack = min(worst_slack, row_slack(u, G, c, b).min())
        u_ref = solve(u_nom, G, c, b, v)
        if u_ref is not None and out.feasible[n]:
            n_compared += 1
            worst_du = max(worst_du, np.linalg.norm(u - u_ref))
            worst_gap = max(worst_gap, np.sum((u - u_nom) ** 2) - np.sum((u_ref - u_nom) ** 2))
        delta = margins(inst)
        surely_feasible = solve(u_nom, G, c + delta, b, scaled_box(v, 1 - MARGIN)) is not None
        surely_infeasible = infeasible(u_nom, G, c - delta, b, scaled_box(v, 1 + MARGIN))
        n_robust += surely_feasible or surely_infeasible
        if (surely_feasible and not out.feasible[n]) or (surely_infeasible and out.feasible[n]):
            disagree.append(n)
    return worst_gap, worst_du, worst_slack, n_compared, n_robust, disagree


def check_least_violating(instances, out):
    """Every infeasible instance: ``u`` minimises the worst raw violation (clarabel's epigraph
    optimum) -> (number checked, worst gap)."""
    gaps = [out.violation[n] - minmax_reference(*live_rows(inst), inst["v"])
            for n, inst in enumerate(instances) if not out.feasible[n]]
    return len(gaps), max(np.abs(gaps), default=0.0)


def check_contract(out, inst, rtol):
    """One instance's result: finite outputs, box satisfied, ``feasible`` truthful,
    ``violation`` consistent (to rtol, 1e-10 in float64, 1e-6 in float32)."""
    u = np.asarray(out.u, np.float64)
    assert np.all(np.isfinite(u)) and np.isfinite(out.violation)
    assert in_box(u, np.asarray(np.asarray(inst["v"], u.dtype), np.float64))
    G, c, b = (np.asarray(x, np.float64) for x in live_rows(inst))
    slack = row_slack(u, G, c, b)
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


def solve_padded(*problem):
    """:data:`filter_small` on :func:`padded` ``(u_nom, G, c, v, b=None)``."""
    return filter_small(*filter_args(padded(*problem)))


# ---------------------------------------------------------------------------------------------
# Gradients.

TARGET = np.array([0.3, -0.2])


def loss(u_nom, G, c, b, mask, v, solve=filter_one):
    """``||u - TARGET||^2 + sum(u)`` of the filter's u (one instance; ``solve`` one of the
    filters above) -> (loss, feasible)."""
    out = solve(u_nom, G, c, b, mask, v)
    return jnp.sum((out.u - TARGET) ** 2) + jnp.sum(out.u), out.feasible


batched_grads = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2, 3), has_aux=True)))
"""((d u_nom, d G, d c, d b), feasible) of :func:`loss` on a batch (N_GRAD in every test)."""
batched_grads_half_planes = jax.jit(jax.vmap(jax.grad(
    lambda *args: loss(*args, solve=half_planes_one), argnums=(0, 1, 2), has_aux=True)))
"""((d u_nom, d G, d c), feasible) of :func:`loss` through :func:`half_planes_one`."""
batched_losses = jax.jit(jax.vmap(loss))
"""(loss (N,), feasible (N,)) on a batch."""
