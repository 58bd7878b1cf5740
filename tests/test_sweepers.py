"""Objectives for Hydra sweepers, and a real Optuna sweep over the batched launcher.

Cost (2 cores): about 10 s by default: the Optuna sweep (in this process, one compile), the
rest < 1 s. The wider-window reuse (~16-23 s, two compiles) and the submitit chunks (~30 s: the
console script and two chunk processes, after the session's reference sweep) are ``slow``
(CI runs them).
"""

import json
import re
import subprocess

import pytest
from conftest import CLI
from helpers.sweeps import console_run
from omegaconf import OmegaConf

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.run.report import objective_value


def _row(t_goal, status=("reached",), c_eff=0.5):
    return {"t_goal": t_goal, "c_eff": c_eff, "status": list(status)}


def test_objective_value_penalises_failed_runs_and_reduces_over_seeds():
    obj = schema.ObjectiveConf(metrics=["t_goal"], statistic="mean", penalty=100.0)
    rows = [_row(10.0), _row(20.0), _row(None, ("timeout",)), _row(5.0, ("reached", "collided"))]
    assert objective_value(obj, rows) == pytest.approx((10 + 20 + 100 + 100) / 4)
    assert objective_value(schema.ObjectiveConf(metrics=["t_goal"], statistic="median",
                                           penalty=100.0), rows) == pytest.approx(60.0)
    # only the statuses named in `failed` count as failures (a null value always does)
    lax = schema.ObjectiveConf(metrics=["t_goal"], statistic="max", penalty=100.0, failed=[])
    assert objective_value(lax, rows) == 100.0
    assert objective_value(lax, rows[:2] + rows[3:]) == 20.0
    # several metrics: a list, in order (a multi-objective sweep)
    two = schema.ObjectiveConf(metrics=["t_goal", "c_eff"], statistic="min", penalty=-1.0)
    assert objective_value(two, [_row(3.0, c_eff=0.25), _row(4.0)]) == [3.0, 0.25]
    # a non-finite value counts as the penalty for its own metric, a failed run for every one
    assert objective_value(two, [_row(float("inf"))]) == [-1.0, 0.5]
    assert objective_value(two, [_row(3.0, ("deadlocked",))]) == [-1.0, -1.0]


@pytest.mark.parametrize("changes, field", [
    ({"objective.metrics": ["t_gaol"]}, "objective.metrics = ['t_gaol']"),
    ({"objective.metrics": "t_goal"}, "objective.metrics = 't_goal'"),
    ({"objective.statistic": "mode"}, "objective.statistic = 'mode'"),
    ({"objective.penalty": float("nan")}, "objective.penalty = nan"),
    ({"objective.failed": ["crashed"]}, "objective.failed = ['crashed']"),
])
def test_bad_objectives_are_config_errors(changes, field):
    with pytest.raises(schema.ConfigError) as e:
        validate(schema.replace(schema.Config(), **changes))
    assert any(p.startswith(field) for p in e.value.problems), e.value.problems


def test_optuna_sweep_runs_each_batch_of_trials_in_one_compilation(tmp_path, run_app, capsys):
    """``calm-jax -m hparams_search=r2_optuna`` (the shipped preset), 5 trials in batches of 2:
    every trial completes, the sweep compiles once (the last batch of 1 reuses the program),
    and the best value and parameters reported are those of the best trial. (In-process, as
    the console script runs it: float32, a fresh rollout cache.)"""
    d = tmp_path / "optuna"
    p = console_run(
        run_app, capsys, "-m", "hparams_search=r2_optuna", "hydra.sweeper.n_trials=5",
        "hydra.sweeper.n_jobs=2", "seeds=2", "sim.horizon=1.0", "world.start=[27.3,0.0]",
        f"hydra.sweep.dir={d}", cwd=tmp_path)
    assert p.returncode == 0, p.stdout
    batches = re.findall(r"Batched sweep: (\d+) jobs \((\d+) calm_jax, (\d+) failed\), (\d+) "
                         r"compilations?", p.stdout)
    assert [int(b[0]) for b in batches] == [2, 2, 1], p.stdout
    assert all(b[2] == "0" for b in batches) and sum(int(b[3]) for b in batches) == 1, p.stdout
    values = [json.loads((d / str(i) / "metrics.json").read_text())["objective"]
              for i in range(5)]
    assert all(isinstance(v, float) for v in values) and min(values) < 120.0  # some reached
    rows = (d / "summary.csv").read_text().splitlines()
    assert len(rows) == 6 and "objective" in rows[0].split(",")
    assert all(",COMPLETED," in r for r in rows[1:])
    best = OmegaConf.load(d / "optimization_results.yaml")
    assert best.best_value == min(values)
    assert set(best.best_params) == {"robot.gamma", "robot.gain", "supervisor.speed_scale"}
    assert f"Best value: {min(values)}" in p.stdout


@pytest.mark.slow  # (about 16-23 s: two window programs; CI runs -m slow)
def test_a_compiled_wider_window_is_reused_with_identical_metrics():
    """A sweeper's next batch may need a smaller active-cell window than one already compiled
    (e.g. a smaller eps): it reuses that program (a wider window only adds masked cells) and
    gets the metrics of its own program, bit for bit."""
    from calm_jax.config.lower import static_for, window_for
    from calm_jax.run import engine

    eng = engine.Engine()
    narrow = schema.replace(schema.Config(), **{"sim.horizon": 0.2, "robot.name": "r2"})
    wide = schema.replace(narrow, **{"perception.sigma_max": 0.3})
    assert window_for([narrow], 0.5) < window_for([wide], 0.5)
    own = engine.run_configs([narrow])[0].metrics  # (a fresh engine: its own program)
    eng.run_configs([wide])
    n = engine.compile_count()
    again = eng.run_configs([narrow])[0].metrics
    assert engine.compile_count() == n  # no new compilation
    wider = [s for s in eng.compiled if s.window == window_for([wide], 0.5)]
    assert wider and static_for(narrow, window_for([narrow], 0.5)) not in wider
    assert again == own


@pytest.mark.slow  # (about 30 s: two submitit processes; CI runs -m slow)
@pytest.mark.subprocess
def test_submitit_chunks_give_the_batched_launchers_results(tmp_path, reference_sweep):
    """``hydra/launcher=batched_submitit_local`` with chunk_size=3: the reference sweep's 6
    jobs go out as 2 submitit jobs (subprocesses here, Slurm array tasks on a cluster), each
    one batched rollout compiled once, and every job's folder gets the metrics of the in-process
    batched launcher, bit for bit, with its marker and summary row."""
    from conftest import REFERENCE_SWEEP

    ref_dir, ref = reference_sweep
    assert ref.returncode == 0, ref.stdout
    d = tmp_path / "chunks"
    p = subprocess.run(
        [CLI, "-m", *REFERENCE_SWEEP, "hydra/launcher=batched_submitit_local",
         "hydra.launcher.chunk_size=3", f"hydra.sweep.dir={d}"], cwd=tmp_path, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=600)
    assert p.returncode == 0, p.stdout
    assert "Submitted 2 chunk(s) of at most 3 jobs (local" in p.stdout, p.stdout
    assert "compilations per chunk: [1, 1]" in p.stdout, p.stdout
    assert "6 jobs (6 calm_jax, 0 failed), 0 compilations" in p.stdout  # none in this process
    for i in range(6):
        got = json.loads((d / str(i) / "metrics.json").read_text())
        assert got == json.loads((ref_dir / str(i) / "metrics.json").read_text()), i
        assert (d / str(i) / "complete.json").is_file() and (d / str(i) / ".hydra").is_dir()
    rows = (d / "summary.csv").read_text().splitlines()
    assert len(rows) == 7 and all(",COMPLETED," in r for r in rows[1:])


def test_the_optuna_preset_composes_over_the_defaults():
    """The preset's own values (seeds, objective, robot) win over the primary config's, and
    it selects the Optuna sweeper although the project's config sets a launcher."""
    import copy

    from hydra import compose, initialize_config_dir
    from hydra.core.singleton import Singleton

    state = copy.deepcopy(Singleton.get_state())  # (left as found, for Hydra's own suites)
    schema.register_configs()
    try:
        with initialize_config_dir(config_dir=schema.CONF_DIR, version_base="1.3"):
            cfg = compose("config", overrides=["hparams_search=r2_optuna"],
                          return_hydra_config=True)
    finally:
        Singleton.set_state(state)
    assert cfg.seeds == 8 and cfg.robot.name == "r2"
    assert list(cfg.objective.metrics) == ["t_goal"] and cfg.objective.penalty == 120.0
    assert cfg.hydra.sweeper._target_.endswith("OptunaSweeper")
    assert cfg.hydra.launcher._target_.endswith("BatchedLauncher")
    assert set(cfg.hydra.sweeper.params) == {"robot.gamma", "robot.gain",
                                             "supervisor.speed_scale"}
