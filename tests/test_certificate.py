"""The per-run certificate: bit bookkeeping, and which runs each precondition voids. Costs about
10 s, nearly all in the two batched runs of :data:`CASES` (the shared 8-run program; the
uncertified tables' build)."""


import numpy as np
import pytest

from calm_jax.config import schema
from calm_jax.model import certificate as cert
from calm_jax.run import engine, report


def test_bits_round_trip_and_every_precondition_is_named():
    names = list(cert.PRECONDITIONS)
    assert len(set(cert.BIT.values())) == len(names)
    held = {n: True for n in names}
    assert int(cert.failed_bits(**held)) == 0 and cert.failed_names(0) == []
    for n in names:
        bits = int(cert.failed_bits(**(held | {n: False})))
        assert cert.failed_names(bits) == [n]
    with pytest.raises(ValueError, match="failed_bits needs"):
        cert.failed_bits(p1=True)


# a short run next to the first Gap opening under each setting
CASES = {
    "baseline": ({"perception.noise_trunc": 3.0}, []),
    "untruncated": ({}, ["noise_truncated"]),
    "loose_truncation": ({"perception.noise_trunc": 4.0}, ["noise_truncated"]),
    "eps_scale": ({"perception.noise_trunc": 3.0, "robot.eps_scale": 0.5}, ["eps_scale"]),
    "uncertified_tables": ({"perception.noise_trunc": 3.0, "world.certified": False},
                           ["lipschitz_certified"]),
    "r2_percentile": ({"perception.noise_trunc": 3.0, "robot.name": "r2",
                       "supervisor.betas": [40.0, 40.0, 40.0, 40.0]}, ["beta_100"]),
}


@pytest.fixture(scope="module")
def runs():
    """Each case's metrics: the certified-table cases in one batch, the uncertified one in
    another (one world per batch: the program every 8-run gap-world batch runs)."""
    base = {"sim.horizon": 2.0, "world.start": [2.6, 0.3], "robot.name": "r1"}
    cfgs = {case: schema.replace(schema.Config(), **(base | ch))
            for case, (ch, _) in CASES.items()}
    out = {}
    for certified in (True, False):
        part = [c for c in cfgs if cfgs[c].world.certified == certified]
        out |= zip(part, (r.metrics for r in engine.run_configs([cfgs[c] for c in part])),
                   strict=True)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_each_precondition_voids_exactly_its_runs(runs, case):
    m = runs[case]
    expected = CASES[case][1]
    # p1 may fail too where the setting breaks it (measured against the true state)
    extra = set(m["certificate"]) - set(expected) - {"p1"}
    assert not extra and set(expected) <= set(m["certificate"]), m["certificate"]
    assert m["certified"] == (not m["certificate"])
    if case in ("baseline", "uncertified_tables", "r2_percentile"):
        assert "p1" not in m["certificate"]  # truncation at the confidence keeps P1
    if case == "r2_percentile":
        assert "below_beta_100" in m["status"]


def test_seed_summary_gives_the_certified_rate_an_exact_interval():
    rows = [{k: 0.0 for k in report.METRIC_KEYS + ("final_progress", "mean_margin")}
            | {"certified": c, "reached_goal": True, "collided": False} for c in (1, 1, 1, 0)]
    s = report.seed_summary(rows)
    assert s["certified"]["mean"] == 0.75 and s["certified"]["n"] == 4
    lo, hi = s["certified"]["ci95"]
    assert 0.0 < lo < 0.75 < hi < 1.0
    assert s["reached_goal"]["ci95"][1] == 1.0 and s["reached_goal"]["ci95"][0] < 1.0
    assert np.isfinite(s["c_eff"]["ci95"]).all()
