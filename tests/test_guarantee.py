"""The MR-CBF guarantee: with P1 enforced (noise truncated at 3 sigma) and beta = 100, no
robot's true state enters h < 0 in random cluttered worlds.

No discretisation tolerance is needed: h_k(p) = ||p - c_k|| - R_k is convex, so
h(x + dt u) >= h(x) + dt grad h(x).u >= (1 - gamma dt) h(x) >= 0 whenever the true state
satisfies the CBF condition (gamma dt = 0.02 < 1)."""

import dataclasses

import pytest

from calm_jax import config as C
from calm_jax.study import run_study


def _study(n_worlds, seeds, horizon):
    cfg = C.replace(C.Config(), **{"perception.noise_trunc": 3.0, "sim.horizon": horizon,
                                   "supervisor.betas": [100.0] * 4, "world.n_pairs": 16})
    sc = dataclasses.replace(C.StudyConf(), robots=["r0", "r1", "r2"], seeds_per_world=seeds,
                             n=n_worlds * seeds * 3, chunk_worlds=min(n_worlds, 16))
    return run_study(cfg, sc, progress=lambda msg: None)


def _assert_safe(res):
    rows = res["rows"]
    assert rows and all(r["status"] != ["world_failed"] for r in rows)
    assert all(r["p1_violation_frac"] == 0.0 for r in rows)  # truncation enforces P1
    bad = [r for r in rows if r["collided"] or r["min_true_h"] < 0]
    assert not bad, bad[:3]


def test_no_collision_under_p1_at_beta_100_small():
    _assert_safe(_study(n_worlds=4, seeds=2, horizon=20.0))


@pytest.mark.slow
def test_no_collision_under_p1_at_beta_100_2100_rollouts():
    _assert_safe(_study(n_worlds=175, seeds=4, horizon=40.0))
