"""The batched rollout: smoke checks for every scenario, determinism across batching, one
compilation per static shape, and the paper's qualitative Gap-world result. Five compiles of
the rollout, each for a property that needs its own program (records in two worlds, batches
of 8 and 16, the tiled full-length scan, the animation's records). By default about 55 s on 2
cores; the batch of 16 (~40 s), the tiled scan (~15 s) and the animation (~25 s) are ``slow``
(CI runs them)."""

import math

import numpy as np
import pytest

from calm_jax.config import schema
from calm_jax.core.sharding import stack_params
from calm_jax.run import engine
from calm_jax.run.report import METRIC_KEYS
from calm_jax.sim.rollout import TRACES

SHORT = {"sim.horizon": 0.4, "sim.record": True}


def _cfg(**changes):
    return schema.replace(schema.Config(), **changes)


def _check_finite_metrics(m):
    for k in METRIC_KEYS:
        assert k in m
        v = m[k]
        assert v is None or isinstance(v, bool) or math.isfinite(v), (k, v)


@pytest.fixture(scope="module")
def scenarios():
    cfgs = [_cfg(**SHORT, **{"world.name": w, "robot.name": r})
            for w in ("gap", "cluttered") for r in ("r0", "r1", "r2")]
    return cfgs, engine.run_configs(cfgs)


def test_every_scenario_runs_with_finite_values(scenarios):
    cfgs, res = scenarios
    n = round(0.4 / 0.02)
    for cfg, r in zip(cfgs, res, strict=True):
        assert r.error is None
        _check_finite_metrics(r.metrics)
        assert r.metrics["world"] == cfg.world.name and r.metrics["robot"] == cfg.robot.name
        rec = r.records
        assert rec["x"].shape == (n, 2) and rec["env"].shape[0] == n
        for k, v in rec.items():
            assert np.all(np.isfinite(np.asarray(v, dtype=float))), k


def test_one_compilation_for_equal_shapes(scenarios):
    """Different data (robot, seed, noise, gamma, supervisor) never recompiles."""
    before = TRACES["batch_rollout"]
    cfgs = [_cfg(**SHORT, **{"world.name": w, "robot.name": r, "seed": 7,
                             "perception.sigma_max": 0.15, "robot.gamma": 2.0,
                             "supervisor.T": 50})
            for w in ("gap", "cluttered") for r in ("r2", "r0", "r1")]
    res = engine.run_configs(cfgs)
    assert all(r.error is None for r in res)
    assert TRACES["batch_rollout"] == before


@pytest.mark.slow  # (about 40 s: the alone and 16-run programs; CI runs -m slow)
def test_metrics_are_bit_identical_alone_and_in_a_batch_of_16():
    """A run's metrics do not depend on its batch: alone (padded to the smallest chunk), or
    among 15 others of other robots, seeds and horizons (one program for every horizon; the
    batch of 16 is gap_e1's program)."""
    base = {"sim.horizon": 2.0}
    alone = engine.run_configs([_cfg(**base, seed=5, **{"robot.name": "r2"})])[0].metrics
    batch = [_cfg(seed=s, **{"robot.name": ("r0", "r1", "r2")[s % 3],
                             "sim.horizon": (1.0, 2.0, 3.0)[s // 3 % 3]}) for s in range(16)]
    batch[11] = _cfg(**base, seed=5, **{"robot.name": "r2"})
    inside = engine.run_configs(batch)[11].metrics
    assert alone == inside
    # the same run as one row of a vectorised seed axis (seeds 3..18) of another job (a batch
    # of 16 again: the program above)
    job = engine.run_configs([_cfg(**base, seed=3, seeds=16, **{"robot.name": "r2"})])[0]
    row = job.metrics["seeds"][2]
    assert row == {k: alone[k] for k in row}


@pytest.fixture(scope="module")
def gap_e1():
    cfgs = [_cfg(**{"robot.name": r, "seed": s}) for r in ("r0", "r1", "r2") for s in range(3)]
    before = TRACES["batch_rollout"]
    res = engine.run_configs(cfgs)
    return {(c.robot.name, c.seed): r.metrics for c, r in zip(cfgs, res, strict=True)}, \
        TRACES["batch_rollout"] - before


def test_gap_world_paper_result(gap_e1):
    """Paper defaults (sigma_max = 0.1), 3 seeds, R0/R1/R2 in ONE compiled call: R0 and R1
    deadlock before the goal, R2 reaches it, no collision; c_eff R2 < R1 < R0 and R2 cuts
    c_eff by >= 50 % relative to R0."""
    m, n_compiles = gap_e1
    assert n_compiles <= 1
    for (robot, _), r in m.items():
        assert not r["collided"] and r["min_true_h"] > 0
        assert r["reached_goal"] == (robot == "r2")
        if robot != "r2":
            assert "deadlocked" in r["status"]
    c = {rb: np.mean([m[(rb, s)]["c_eff"] for s in range(3)]) for rb in ("r0", "r1", "r2")}
    assert c["r2"] < c["r1"] < c["r0"]
    assert 1 - c["r2"] / c["r0"] >= 0.5


@pytest.mark.slow  # (about 15 s: the tiled full-horizon scan; CI runs -m slow)
def test_early_exit_and_tiling_match_the_full_horizon_scan():
    """Stopping once every run is done changes no metric (a done run's state is frozen), nor
    does running the batch tile by tile: the early-exit loop on the whole batch (the program
    every 8-run gap-world batch runs) against the full-horizon scan in 4 tiles of 2 runs (one
    new program for both properties; the early-exit loop is tiled by the same wrapper)."""
    import dataclasses

    from calm_jax.sim.rollout import batch_rollout

    cfgs = [_cfg(**{"robot.name": r, "seed": s, "sim.horizon": 24.0,
                    "world.start": [17.0, 0.0]}) for r in ("r0", "r2") for s in range(4)]
    g = engine.Engine().build_group(engine.validated_jobs(cfgs))
    params = stack_params(g.params)
    fast, _ = batch_rollout(g.static)(g.worlds, g.tables, params)
    full, _ = batch_rollout(dataclasses.replace(g.static, n_steps=1200, tile=2))(
        g.worlds, g.tables, params)
    assert np.asarray(fast["deadlocked"]).any() and np.asarray(fast["reached_goal"]).any()
    for k in METRIC_KEYS + ("status", "soft_time", "soft_violation"):
        a, b = np.asarray(fast[k]), np.asarray(full[k])
        if k.startswith("soft_"):  # float sums whose order XLA may fuse differently per
            # program and batch shape: equal to rounding; every metric is bit-identical
            assert np.allclose(a, b, rtol=1e-9), k
        else:
            assert np.array_equal(a, b, equal_nan=True), k


def test_frame_steps_decimate_to_the_alive_steps():
    from calm_jax.io.animate import MAX_FRAMES, frame_steps

    alive = np.arange(3000) < 2345
    steps = frame_steps(alive)
    assert len(steps) <= MAX_FRAMES + 1 and steps[0] == 0 and steps[-1] == 2344
    assert np.all(np.diff(steps) > 0) and np.all(alive[steps])
    assert list(frame_steps(np.ones(5, bool))) == [0, 1, 2, 3, 4]


@pytest.mark.slow  # (about 25 s: the recording rollout and the GIF; CI runs -m slow)
def test_sim_animate_writes_a_gif_per_seed(run_app, tmp_path):
    """calm-jax robot=r2 seeds=2 sim.animate=true sim.animate_seeds=1 (the app in-process): a
    GIF for the animated seed only, a frame per step of the 0.2 s run, and no records.npz
    (the records are kept for the animation only)."""
    from PIL import Image

    assert run_app("robot=r2", "seeds=2", "sim.horizon=0.2", "sim.animate=true",
                   "sim.animate_seeds=1", f"hydra.run.dir={tmp_path}") == 0
    with Image.open(tmp_path / "rollout_seed0.gif") as im:
        assert im.n_frames == round(0.2 / 0.02) and im.size[0] >= 600
    assert not (tmp_path / "rollout_seed1.gif").exists()  # (animate_seeds = 1 of the 2)
    assert (tmp_path / "metrics.json").is_file() and not (tmp_path / "records.npz").exists()


def test_records_need_the_scan():
    """Per-step records exist only in the fixed-length scan (no compile: the check is at
    construction)."""
    from calm_jax.sim.params import Static

    with pytest.raises(ValueError, match="Static.record = True needs the fixed-length scan"):
        Static(record=True)
    assert Static(record=True, n_steps=20).n_steps == 20
