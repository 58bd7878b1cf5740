"""The MR-CBF guarantee: with P1 enforced (noise truncated at 3 sigma) and beta = 100, no
robot's true state enters h < 0 in random cluttered worlds.

No discretisation tolerance is needed: h_k(p) = ||p - c_k|| - R_k is convex, so
h(x + dt u) >= h(x) + dt grad h(x).u >= (1 - gamma dt) h(x) >= 0 whenever the true state
satisfies the CBF condition (gamma dt = 0.02 < 1).

Cost (2 cores, otherwise idle): the small study about 19 s in the default run; the
certified-runs property test (about 30 s: 3 examples of 25 runs, one rollout compile, the 13
worlds' tables built once) and the 2100-rollout study are ``slow`` (excluded by default, run
by CI)."""

import dataclasses
import functools
import math

import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.run import engine
from calm_jax.run.study import run_study


def _study(n_worlds, seeds, horizon, chunk_worlds=16):
    cfg = schema.replace(schema.Config(), **{"perception.noise_trunc": 3.0, "sim.horizon": horizon,
                                   "supervisor.betas": [100.0] * 4, "world.n_pairs": 16})
    sc = dataclasses.replace(schema.StudyConf(), robots=["r0", "r1", "r2"], seeds_per_world=seeds,
                             n=n_worlds * seeds * 3, chunk_worlds=chunk_worlds)
    return run_study(cfg, sc, progress=lambda msg: None)


def _assert_safe(res):
    rows = res["rows"]
    assert rows and all(r["status"] != ["world_failed"] for r in rows)
    assert all(r["p1_violation_frac"] == 0.0 for r in rows)  # truncation enforces P1
    bad = [r for r in rows if r["collided"] or r["min_true_h"] < 0]
    assert not bad, bad[:3]
    # only infeasible steps (tight random worlds) void these runs' certificates
    assert all(set(r["certificate"]) <= {"feasible"} for r in rows)
    assert all(r["certified"] == (r["infeasible_steps"] == 0) for r in rows)


def test_no_collision_under_p1_at_beta_100_small():
    # (a world per chunk: 6 runs, tests/test_study.py's program)
    _assert_safe(_study(n_worlds=4, seeds=2, horizon=20.0, chunk_worlds=1))


@pytest.mark.slow
def test_no_collision_under_p1_at_beta_100_2100_rollouts():
    _assert_safe(_study(n_worlds=175, seeds=4, horizon=40.0))


# ---------------------------------------------------------------------------------------------
# The certificate: no run whose certificate holds ever collides, over random VALID configs.

# Starts on each world's route, 0.5-1 m of barrier clearance before an opening (the filter
# acts within the short horizon). Every example uses every start (round robin), so every
# example has the same worlds, hence the same padded shapes: one compilation for all.
_STARTS = {"gap": ([2.6, 0.3], [6.6, 0.0], [11.2, 0.0], [16.8, 0.0], [22.4, 0.0], [19.0, 0.2]),
           "cluttered": ([2.8, -4.0], [8.4, -3.0], [9.8, -2.0], [11.2, -1.0], [15.6, 1.6],
                         [17.2, 2.2])}
_HORIZON = 3.0


def _anchor():
    """A job with the largest error-box half-width the strategy can draw: it fixes the
    static active-cell window of every example (so they share one compiled program)."""
    return schema.replace(schema.Config(), **{
        "perception.sigma_max": 0.2, "perception.sigma_min": 0.2, "robot.eps_scale": 1.5,
        "supervisor.v_maxs": [2.0] * 4, "sim.horizon": _HORIZON, "world.n_pairs": 16})


@functools.cache
def _engine() -> engine.Engine:
    """One engine for every example: the 13 worlds' tables (a world per start: the start is
    part of its config) are built by the first example and kept (its table cache), as a
    tuning loop keeps them; the compiled rollout is shared in any case (one signature)."""
    return engine.Engine()


@st.composite
def _valid_config(draw):
    sigma_max = draw(st.floats(0.02, 0.2))
    conf = draw(st.sampled_from([2.0, 3.0]))
    levels = sorted(draw(st.lists(st.floats(0.3, 2.0), min_size=4, max_size=4)))
    changes = {
        "robot.name": draw(st.sampled_from(["r0", "r1", "r2"])),
        "robot.gamma": draw(st.floats(0.2, 49.0)),  # gamma dt < 1 at dt = 0.02
        "robot.gain": draw(st.floats(0.5, 4.0)),
        "robot.eps_scale": draw(st.sampled_from([1.0, 1.0, 1.25, 1.5, 0.7])),
        "perception.sigma_max": sigma_max,
        "perception.sigma_min": draw(st.floats(0.01, 1.0)) * sigma_max,
        "perception.confidence": conf,
        "perception.noise_trunc": draw(st.sampled_from([conf, conf, 0.5 * conf, math.inf])),
        "supervisor.betas": draw(st.sampled_from([[100.0] * 4, [40.0, 60.0, 80.0, 100.0]])),
        "supervisor.v_maxs": levels,
        "seed": draw(st.integers(0, 10**6)),
        "sim.horizon": _HORIZON, "world.n_pairs": 16}
    return schema.replace(schema.Config(), **changes)


@pytest.mark.slow  # (about 30 s: its own compile; the small study above stays in the default run)
@settings(max_examples=3, deadline=None, derandomize=True,
          phases=(Phase.explicit, Phase.reuse, Phase.generate))  # (no shrinking: each
# example is a batch of rollouts; a failure prints the offending runs' metrics instead)
@given(st.lists(_valid_config(), min_size=24, max_size=24))
def test_certified_runs_never_collide(drawn):
    """Random valid configs (worlds, starts, noise and its truncation, gamma, levels, speeds,
    robots), run as one batch: no certified run collides, and the test is not vacuous (some
    certified runs pass within 0.5 m of an obstacle)."""
    places = [(w, s) for w in _STARTS for s in _STARTS[w]]
    cfgs = [_anchor()] + [validate(schema.replace(c, **{"world.name": places[i % 12][0],
                                                      "world.start": places[i % 12][1]}))
                          for i, c in enumerate(drawn)]
    results = engine.run_configs(cfgs, engine=_engine())
    rows = [r.metrics for r in results]
    assert all(r.error is None for r in results)
    certified = [m for m in rows if m["certified"]]
    bad = [m for m in certified if m["collided"] or m["min_true_h"] < 0]
    assert not bad, bad[:2]
    close = [m for m in certified if m["min_true_h"] < 0.5]
    print(f"\n{len(certified)} of {len(rows)} runs certified, {len(close)} of them within "
          f"0.5 m of an obstacle; uncertified: "
          f"{sorted({n for m in rows for n in m['certificate']})}")
    assert len(close) >= 3
