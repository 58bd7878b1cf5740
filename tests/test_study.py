"""Seed studies: a tiny study writes its table, summary and figure, compiles once for all its
chunks, and its per-run metrics equal those of the same runs through engine.run_configs.

Its shards resume a killed study and merge from submitit to the same runs.csv.

Cost (2 cores, otherwise idle): about 29 s: the tiny study ~15 s (its one rollout compile, which
the run_configs comparison, the resume and the submitit merge reuse), the rest ~3 s each or
less; the 4-process submitit check is marked slow (about 70 s).
"""

import csv
import dataclasses
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from calm_jax.cli import study as cli_study
from calm_jax.config import schema
from calm_jax.core import tree
from calm_jax.run import engine, stats, study
from calm_jax.run.report import METRIC_KEYS
from calm_jax.sim.rollout import TRACES
from calm_jax.worlds.builders import random_cluttered_world
from calm_jax.worlds.world import narrowest_opening

SC = schema.StudyConf(n=12, robots=["r0", "r1", "r2"], seeds_per_world=2, world_seed=5, seed=3,
                 chunk_worlds=1, table_batch=1)
BASE = schema.replace(schema.Config(), **{"sim.horizon": 2.0, "world.n_pairs": 16})
"""(The studies' n_pairs: the program of tests/test_guarantee.py's small study, one world and
6 runs per chunk, whatever the horizon.)"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    before = TRACES["batch_rollout"]
    res = study.run_study(BASE, SC, progress=lambda msg: None)
    traces = TRACES["batch_rollout"] - before
    return res, study.write_study(res, out), traces


def test_study_enumerates_robots_worlds_and_seeds():
    runs = study.study_runs(SC)
    assert len(runs) == 12 and {r.world_seed for r in runs} == {5, 6}
    assert [r.robot for r in runs[:3]] == ["r0", "r1", "r2"]
    assert [r.noise_seed for r in runs] == [3] * 3 + [4] * 3 + [5] * 3 + [6] * 3
    assert len(study.study_runs(schema.StudyConf(n=10, seeds_per_world=2))) == 10


def test_tiny_study_writes_csv_summary_and_figure(tiny):
    res, paths, traces = tiny
    assert traces <= 1  # both chunks share one compiled rollout
    with open(paths["csv"], newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and tuple(rows[0]) == study.COLUMNS
    w5 = narrowest_opening(random_cluttered_world(5))
    assert float(rows[0]["narrowest_opening"]) == pytest.approx(w5)
    s = json.loads(paths["summary"].read_text())
    assert s["runs"] == 12 and s["worlds"] == 2 and set(s["robots"]) == {"r0", "r1", "r2"}
    for e in s["robots"].values():
        assert e["runs"] == 4
        lo, hi = e["reached_goal"]["ci95"]
        assert 0.0 <= lo <= e["reached_goal"]["rate"] <= hi <= 1.0
        assert e["collided"]["count"] == 0
        assert set(METRIC_KEYS) <= set(e["metrics"])
    assert s["timing"]["peak_rss_mib"] > 0
    png = paths["figure"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_study_metrics_equal_run_configs(tiny):
    res, _, _ = tiny
    for ws in (5,):  # world 6 runs the same code in the second chunk
        rows = [r for r in res["rows"] if r["world_seed"] == ws]
        cfgs = [schema.replace(BASE, **{"world.name": "random", "world.table_seed": ws,
                                   "robot.name": r["robot"], "seed": r["noise_seed"]})
                for r in rows]
        # (in chunks of the study's size: the same compiled rollout runs them, so what is
        # compared is the rest of the path: the worlds, tables and parameters each builds)
        chunk = SC.chunk_worlds * SC.seeds_per_world * len(SC.robots)
        ref = engine.run_configs(cfgs, engine=engine.Engine(max_chunk=chunk))
        for row, rr in zip(rows, ref, strict=True):
            assert rr.error is None
            for k in METRIC_KEYS:
                a, b = row[k], rr.metrics[k]
                if isinstance(b, float) and not isinstance(b, bool):
                    assert a == pytest.approx(b, rel=1e-9, abs=1e-9), (ws, row["robot"], k)
                else:
                    assert a == b, (ws, row["robot"], k)
            assert row["status"] == rr.metrics["status"]


def test_batched_tables_equal_build_tables():
    """Same key, same world: the batched build (the study's settings, so its compiled builder
    is shared with the study fixture) equals build_tables."""
    from calm_jax.model.lipschitz import build_tables

    w = random_cluttered_world(2)
    wc = BASE.world
    t = study.build_tables_batched([2], tree.stack([w]), wc.cell, wc.n_pairs,
                                   n_global_pairs=SC.n_global_pairs, batch=SC.table_batch)
    ref = build_tables(jax.random.key(2), w, wc.cell, wc.n_pairs,
                       n_global_pairs=SC.n_global_pairs)
    np.testing.assert_allclose(t.slopes[0], ref.slopes, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(t.global_L[0], ref.global_L, rtol=1e-12, atol=1e-12)


def test_a_world_that_cannot_be_built_is_reported_not_fatal(monkeypatch):
    real = study.random_cluttered_world

    def flaky(seed, **kw):
        if seed == 6:
            raise ValueError("no valid world")
        return real(seed, **kw)

    monkeypatch.setattr(study, "random_cluttered_world", flaky)
    res = study.run_study(BASE, SC, progress=lambda msg: None)
    bad = [r for r in res["rows"] if r["world_seed"] == 6]
    assert len(bad) == 6 and all(r["status"] == ["world_failed"] for r in bad)
    assert res["summary"]["failed_worlds"] == [6]
    assert res["summary"]["failed_reasons"] == {"6": "no valid world"}
    assert all(r["reached_goal"] is not None for r in res["rows"] if r["world_seed"] == 5)


def test_a_study_where_no_world_can_be_built_exits_1_with_the_reasons(monkeypatch, tmp_path,
                                                                      capsys):
    def never(seed, **kw):
        raise ValueError(f"no layout for seed {seed}")

    monkeypatch.setattr(study, "random_cluttered_world", never)
    cfg = schema.replace(BASE, study=dataclasses.replace(SC, out=str(tmp_path), figure=False))
    with pytest.raises(SystemExit) as e:
        cli_study.study_app(cfg)
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "worlds could not be built" in err and "no layout for seed" in err
    assert "no run could run" in err and (tmp_path / study.CSV_FILE).exists()


def test_summary_figures_and_their_methods(tiny):
    """Exact rates with the collision upper bound, means with an interval over worlds, the
    robots paired on the same worlds and noise seeds (tests/test_stats.py checks each method
    against an independent computation)."""
    s = tiny[0]["summary"]
    for e in s["robots"].values():
        col = e["collided"]
        assert col["upper95"] == pytest.approx(1 - 0.05 ** (1 / 4)) and "one-sided" in \
            col["upper_method"]
        assert e["reached_goal"]["method"] == stats.METHODS["rate"]
        assert e["metrics"]["min_true_h"]["method"] == stats.METHODS["clustered"]
    assert set(s["paired"]) == {"r1-r0", "r2-r0"}
    d = s["paired"]["r2-r0"]["reached_goal"]
    assert d["n"] == 4 and d["method"] == stats.METHODS["paired_clustered"]
    rows = {(r["robot"], r["world_seed"], r["noise_seed"]): r for r in tiny[0]["rows"]}
    diffs = [float(rows[("r2", w, n)]["reached_goal"]) - float(rows[("r0", w, n)]["reached_goal"])
             for (rb, w, n) in rows if rb == "r2"]
    assert d["mean_difference"] == pytest.approx(np.mean(diffs))


def test_console_line_quotes_figures_as_a_reader_would(tmp_path, capsys):
    """The study command's summary: rates as '<count> = <percent> % [<lo>, <hi>]' with one
    decimal, the collision bound, the paired comparisons and the methods (the tiny study's
    program: no new compile)."""
    cfg = schema.replace(BASE, study=dataclasses.replace(SC, out=str(tmp_path), figure=False))
    cli_study.study_app(cfg)
    err = capsys.readouterr().err
    assert re.search(r"r2: 4 runs; goal \d = \d+\.\d % \[\d+\.\d, \d+\.\d\]; collisions "
                     r"0 = 0\.0 % \[0\.0, 60\.2\] \(<= 52\.7 %\)", err), err
    assert "r2 - r0 on the same worlds and seeds: " in err and "(4 pairs" in err
    assert "Clopper-Pearson" in err and "bootstrap over worlds" in err


class _Killed(Exception):
    pass


def _kill_after_first_shard(msg):
    if msg.startswith("study: runs"):
        raise _Killed(msg)


def test_a_killed_study_resumes_to_a_byte_identical_runs_csv(tiny, tmp_path):
    """Killed after its first shard, the same study rerun loads that shard and computes the
    other: runs.csv is byte-identical to the uninterrupted study's. A changed setting or a
    changed code recomputes (the tiny study's program: no new compile)."""
    from calm_jax.run import shards

    with pytest.raises(_Killed):
        study.run_study(BASE, SC, out=tmp_path, progress=_kill_after_first_shard)
    assert sorted(p.name for p in (tmp_path / shards.SHARD_DIR).iterdir()) == [
        "shard-00000.json"]
    said = []
    res = study.run_study(BASE, SC, out=tmp_path, progress=said.append)
    assert any("1 of 2 shard(s) done by an earlier run" in m for m in said), said
    paths = study.write_study(res, tmp_path / "resumed", figure=False)
    assert paths["csv"].read_bytes() == tiny[1]["csv"].read_bytes()

    said.clear()
    other = schema.replace(BASE, **{"robot.gain": 2.5})
    study.run_study(other, SC, out=tmp_path, progress=said.append)
    assert not any("earlier run" in m for m in said)  # (and its shards replace the others)
    assert study._store(study._plan(BASE, SC), tmp_path).load(0) is None
    store = study._store(study._plan(other, SC), tmp_path)
    assert store.load(0) is not None
    other_code = dict(shards.code_identity(), sources_sha256="0" * 64)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(shards, "code_identity", lambda: other_code)
        assert store.load(0) is None


def test_shards_sent_to_submitit_merge_to_the_same_runs_csv(tiny, tmp_path, monkeypatch):
    """study.launcher=submitit_local runs each missing shard as a job of one array and merges
    them in order: runs.csv as one process writes it. (submitit's in-process debug cluster
    stands in for the local processes here; the real 4-process run is
    test_four_submitit_workers_match_one_process, marked slow.)"""
    from calm_jax.run import shards

    monkeypatch.setitem(shards.CLUSTERS, "submitit_local", "debug")
    sc = dataclasses.replace(SC, launcher="submitit_local", workers=4, out=str(tmp_path))
    said = []
    res = study.run_study(BASE, sc, out=tmp_path, progress=said.append)
    assert any("2 shard(s) sent to submitit" in m for m in said), said
    paths = study.write_study(res, tmp_path / "merged", figure=False)
    assert paths["csv"].read_bytes() == tiny[1]["csv"].read_bytes()


@pytest.mark.slow
@pytest.mark.subprocess
def test_four_submitit_workers_match_one_process(tmp_path):
    """The real thing, as a user runs it: a 4-shard study on 4 submitit_local worker
    processes writes the runs.csv of one process (about 45 s on 2 cores)."""
    cli = str(Path(sys.executable).parent / "calm-jax-study")
    args = ["study.n=48", "study.chunk_worlds=1", "study.figure=false", "sim.horizon=2.0"]
    for name, extra in (("one", []), ("four", ["study.launcher=submitit_local",
                                                "study.workers=4"])):
        subprocess.run([cli, *args, *extra, f"study.out={tmp_path / name}"], check=True,
                       stdin=subprocess.DEVNULL, capture_output=True)
    assert len(list((tmp_path / "four" / "shards").iterdir())) == 4
    assert (tmp_path / "four" / study.CSV_FILE).read_bytes() == \
        (tmp_path / "one" / study.CSV_FILE).read_bytes()


def test_bad_study_config_is_an_error_before_compiling():
    with pytest.raises(schema.ConfigError, match="study.robots"):
        study.run_study(BASE, schema.StudyConf(robots=["r9"]))
    with pytest.raises(schema.ConfigError, match="study.n"):
        study.run_study(BASE, schema.StudyConf(n=0))
    # settings for which no random world exists, whatever the seed
    with pytest.raises(schema.ConfigError, match=r"study.min_opening = 1.5: .*1.514"):
        study.run_study(BASE, schema.StudyConf(min_opening=1.5))
    with pytest.raises(schema.ConfigError, match="study.n_obstacles = 6"):
        study.run_study(BASE, schema.StudyConf(n_obstacles=6))
    with pytest.raises(schema.ConfigError, match=r"study.launcher = 'slurm': must be one of"):
        study.run_study(BASE, schema.StudyConf(launcher="slurm"))
    with pytest.raises(schema.ConfigError, match="study.launcher = 'submitit_local': needs an "
                                                 "output folder"):
        study.run_study(BASE, schema.StudyConf(launcher="submitit_local"))
    with pytest.raises(schema.ConfigError, match="study.workers = 0"):
        study.run_study(BASE, schema.StudyConf(workers=0), out="/tmp")
    assert math.isfinite(study.peak_rss_mib())


def test_a_study_summary_becomes_tracker_metrics(tiny):
    """What hydra/callbacks=mlflow logs for a study (calm_jax.io.tracking): every robot's
    rates, bounds and means with their intervals, under <robot>.<name>.<figure>."""
    from calm_jax.io import tracking

    s = tiny[0]["summary"]
    m = tracking.study_metrics(s)
    assert m["runs"] == 12.0
    assert m["r2.collided.upper95"] == s["robots"]["r2"]["collided"]["upper95"]
    assert m["r0.reached_goal.count"] == s["robots"]["r0"]["reached_goal"]["count"]
    ce = s["robots"]["r1"]["metrics"]["c_eff"]
    assert (m["r1.c_eff.mean"], m["r1.c_eff.ci95_lo"], m["r1.c_eff.ci95_hi"]) == (
        ce["mean"], *ce["ci95"])
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())
