"""Hydra integration: composition, the batched launcher, the calm sweeper, experiments.

Three real sweeps, 1 s horizon: the session's reference sweep (``reference_sweep``: the installed
``calm-jax -m`` with the batched launcher, a subprocess shared with tests/test_resume.py and
tests/test_sweepers.py), and two multiruns in this process as the console script runs them
(tests/helpers/sweeps.py): Hydra's basic launcher (bit-identical to the reference) and a sweep
with an invalid job. Hydra's integration suite and the plugin scan start fresh Pythons.

Cost (2 cores): about 85 s alone by default: the reference sweep (one compile of the batched
rollout; loaded from the session's XLA cache where another file ran it first), the two
in-process sweeps (one rollout compile each), Hydra's integration suite (a fresh Python per
test), the e2 design and the rest ~1 s each. The MLflow callback's in-process sweep (~29 s) is
``slow`` (CI runs it).
"""

import copy
import csv
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.sweeps import console_run
from hydra import compose, initialize_config_dir, version
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.singleton import Singleton
from hydra.errors import ConfigCompositionException
from hydra.test_utils.launcher_common_tests import (
    BatchedSweeperTestSuite,
    IntegrationTestSuite,
    LauncherTestSuite,
)
from hydra.utils import instantiate
from omegaconf import OmegaConf

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.run.report import METRIC_KEYS

REPO = Path(__file__).resolve().parent.parent
CONF = str(REPO / "conf")
FAST = ["sim.horizon=1.0"]
SWEEP = ["robot=r0,r1,r2", "seed=0,1"]
METRICS_KEYS = set(METRIC_KEYS) | {"world", "robot", "seed"}


def CalmSweeper(**kw):  # noqa: N802
    """The calm sweeper, looked up now: Hydra's plugin scan re-executes plugin modules (and
    hydra's basic_sweeper), so a class imported at the top of this file can go stale."""
    mod = importlib.import_module("hydra_plugins.calm_list_sweeper.calm_sweeper")
    return mod.CalmSweeper(**kw)


@pytest.fixture(autouse=True)
def _restore_hydra_singletons():
    """Leave Hydra's global state (ConfigStore, plugins, version base) as this test found it:
    compose() below sets version_base 1.3, Hydra's launcher suites expect the 1.1 default."""
    state = copy.deepcopy(Singleton.get_state())
    yield
    Singleton.set_state(state)


def _compose(overrides=(), hydra_cfg=False):
    schema.register_configs()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra_cfg)


# -- composition --------------------------------------------------------------------------


def test_compose_default():
    cfg = _compose(hydra_cfg=True)
    assert cfg.world.name == "gap" and cfg.robot.name == "r0" and cfg.seed == 0
    assert cfg.experiment is None
    assert cfg.hydra.launcher._target_.endswith("BatchedLauncher")
    # Hydra's own sweeper by default, so a user's file or the command line can pick another
    assert cfg.hydra.sweeper._target_.endswith("BasicSweeper")
    assert _compose(["+experiment=e2"], hydra_cfg=True).hydra.sweeper._target_.endswith(
        "CalmSweeper")
    validate(schema.to_config(_compose()))


@pytest.mark.parametrize(
    "name, robot, params",
    [
        ("e1", "r0", {"world": "gap,cluttered", "robot": "r0,r1,r2", "seed": "0,1,2"}),
        ("e2", "r2", None),
        ("e3", "r2", {"perception.sigma_max": "0.1,0.15,0.2"}),
    ],
)
def test_compose_experiments(name, robot, params):
    cfg = _compose([f"+experiment={name}"], hydra_cfg=True)
    assert cfg.experiment == name and cfg.robot.name == robot and cfg.world.name == "gap"
    assert cfg.seed == 0
    sw = cfg.hydra.sweeper
    assert (OmegaConf.to_container(sw.params) if sw.params is not None else None) == params
    if name == "e2":
        assert list(sw.one_at_a_time) == [f"supervisor.{k}" for k in
                                          ("T", "T_hold", "h_rel", "h_up", "eta_rel", "eta_up")]


@pytest.mark.parametrize(
    "override, needle",
    [("robot.gama=1", "gama"), ("seed=abc", "seed"), ("world=nowhere", "nowhere")],
)
def test_bad_overrides_fail_at_composition(override, needle):
    with pytest.raises(ConfigCompositionException) as e:
        _compose([override])
    assert needle in str(e.value) + str(e.value.__cause__)


# -- the calm sweeper -----------------------------------------------------------------------


def _jobs(sweeper, args=()):
    return sweeper.job_list(list(args))


def test_calm_sweeper_is_basic_for_cartesian_sweeps():
    args = ["robot=r0,r1", "seed=range(0,3)", "sim.horizon=1.0"]
    parser = OverridesParser.create()
    basic = BasicSweeper.split_arguments(parser.parse_overrides(args), None)[0]
    assert _jobs(CalmSweeper(), args) == basic and len(basic) == 6
    s = CalmSweeper(params={"world": "gap,cluttered"})
    assert len(_jobs(s, args)) == 12
    # batches as the basic sweeper does (default: everything in one launch)
    ovs = parser.parse_overrides(args)
    assert [len(b) for b in CalmSweeper().split_arguments(ovs, None)] == [6]
    assert [len(b) for b in CalmSweeper().split_arguments(ovs, 4)] == [4, 2]


def test_calm_sweeper_one_at_a_time():
    s = CalmSweeper(params={"seed": "0,1"},
                    one_at_a_time={"a.x": [1, 2.5], "b": "p,q,r", "c": [True, None]})
    jobs = _jobs(s, ["d=7"])
    assert len(jobs) == 2 * (2 + 3 + 2)
    assert jobs[0] == ["seed=0", "d=7", "a.x=1"]
    assert jobs[3] == ["seed=0", "d=7", "b=q"]
    assert jobs[5] == ["seed=0", "d=7", "c=true"]
    assert jobs[6] == ["seed=0", "d=7", "c=null"]
    assert jobs[7] == ["seed=1", "d=7", "a.x=1"]
    # a one-at-a-time key replaces that key's fixed or swept override
    assert _jobs(CalmSweeper(one_at_a_time={"d": [1, 2]}), ["d=7"]) == [["d=1"], ["d=2"]]


def test_e2_design_has_32_jobs_and_one_invalid():
    cfg = _compose(["+experiment=e2"], hydra_cfg=True)
    sweeper = instantiate(cfg.hydra.sweeper)
    assert type(sweeper).__name__ == "CalmSweeper"
    jobs = _jobs(sweeper)
    assert len(jobs) == 32 and all(len(j) == 1 for j in jobs)
    assert jobs[0] == ["supervisor.T=1"] and jobs[-1] == ["supervisor.eta_up=0.11"]
    errors = {}
    for job in jobs:
        c = _compose(["+experiment=e2", *job])
        assert c.robot.name == "r2" and c.seed == 0 and c.experiment == "e2"
        try:
            validate(schema.to_config(c))
        except schema.ConfigError as e:
            errors[job[0]] = str(e)
    # eta_rel = 0.05 is not < the default eta_up = 0.05; every other design point validates
    assert list(errors) == ["supervisor.eta_rel=0.05"]
    assert "supervisor.eta_rel = 0.05" in errors["supervisor.eta_rel=0.05"]


# -- real sweeps ------------------------------------------------------------------------------


def _sweep(run_app, capsys, d: Path, *args: str):
    """``calm-jax -m *args`` into d, in this process as the console script runs it (float32, a
    fresh rollout cache: its compilations are a fresh process's)."""
    d.parent.mkdir(parents=True, exist_ok=True)
    return console_run(run_app, capsys, "-m", *args, f"hydra.sweep.dir={d}", cwd=d.parent)


def _metrics(d: Path, n: int) -> list[dict]:
    return [json.loads((d / str(i) / "metrics.json").read_text()) for i in range(n)]


@pytest.mark.subprocess
def test_batched_multirun(reference_sweep):
    """The session's reference sweep: the installed ``calm-jax -m`` with the batched launcher
    (a subprocess, shared with tests/test_resume.py and tests/test_sweepers.py)."""
    d, p = reference_sweep
    assert p.returncode == 0, p.stdout
    for i in range(6):
        assert (d / str(i) / ".hydra" / "config.yaml").is_file()
        assert (d / str(i) / ".hydra" / "overrides.yaml").is_file()
    ms = _metrics(d, 6)
    for m in ms:
        assert METRICS_KEYS <= set(m), METRICS_KEYS - set(m)
    assert [(m["robot"], m["seed"]) for m in ms] == [
        (r, s) for r in ("r0", "r1", "r2") for s in (0, 1)]
    with open(d / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    assert [r["job"] for r in rows] == [str(i) for i in range(6)]
    assert rows[5]["overrides"] == "robot=r2 seed=1 sim.horizon=1.0"
    assert all(r["status"] == "COMPLETED" for r in rows)
    assert {"world", "robot", "seed", *METRIC_KEYS} <= set(rows[0])
    assert float(rows[3]["min_true_h"]) == ms[3]["min_true_h"]
    assert "6 jobs (6 calm_jax, 0 failed), 1 compilation of the batched rollout" in p.stdout
    assert "was not used" not in p.stdout


@pytest.mark.subprocess  # (the reference sweep it compares with)
def test_basic_launcher_gives_identical_metrics(run_app, capsys, tmp_path, reference_sweep):
    """Hydra's basic launcher (in-process, one job at a time) gives the metrics of the batched
    reference sweep (the console script's), bit for bit."""
    d = tmp_path / "basic"
    p = _sweep(run_app, capsys, d, *SWEEP, *FAST, "hydra/launcher=basic")
    assert p.returncode == 0, p.stdout
    assert not (d / "summary.csv").exists()
    assert reference_sweep[1].returncode == 0, reference_sweep[1].stdout
    assert _metrics(d, 6) == _metrics(reference_sweep[0], 6)  # bit-identical floats


@pytest.mark.slow  # (about 29 s: an in-process sweep and MLflow's store; CI runs -m slow)
def test_mlflow_callback_logs_each_job_and_mlflow_reads_them_back(run_app, capsys, tmp_path):
    """``hydra/callbacks=mlflow``: a 6-job sweep is 6 MLflow runs in the local store, each with
    the job's config as params, its metrics.json figures as metrics and the file as an
    artifact, read back through MLflow's own client (about 13 s: the in-process sweep)."""
    mlflow = pytest.importorskip("mlflow")  # (the test extra installs it)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    d = tmp_path / "tracked"
    p = _sweep(run_app, capsys, d, *SWEEP, *FAST, "hydra/callbacks=mlflow",
               f"hydra.callbacks.mlflow.tracking_uri={uri}",
               "hydra.callbacks.mlflow.experiment=tracked")
    assert p.returncode == 0, p.stdout
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("tracked").experiment_id])
    assert len(runs) == 6 and {r.info.status for r in runs} == {"FINISHED"}
    by_job = {(r.data.params["robot.name"], int(r.data.params["seed"])): r for r in runs}
    assert set(by_job) == {(rb, s) for rb in ("r0", "r1", "r2") for s in (0, 1)}
    for i, m in enumerate(_metrics(d, 6)):
        run = by_job[(m["robot"], m["seed"])]
        assert run.data.metrics["c_eff"] == pytest.approx(m["c_eff"], rel=1e-6)
        assert run.data.metrics["reached_goal"] == float(m["reached_goal"])
        assert run.data.params["sim.horizon"] == "1.0"
        assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["metrics.json"]
        assert run.data.tags["hydra.output_dir"] == str(d / str(i))


def test_invalid_job_fails_alone(run_app, capsys, tmp_path):
    """sigma_min = 0.5 > sigma_max = 0.1 fails that job only; jobs 0 and 2 are the same job
    (both still precomputed, one compilation); seeds=2 puts seed means in summary.csv.
    (In-process: the exit code is Hydra's, the output the app's stdout and stderr.)"""
    d = tmp_path / "invalid"
    p = _sweep(run_app, capsys, d, "perception.sigma_min=0.02,0.5,0.02", "seeds=2", *FAST)
    assert p.returncode != 0
    assert "perception.sigma_min = 0.5" in p.stdout
    assert not (d / "1" / "metrics.json").exists()
    m0, m2 = (json.loads((d / str(i) / "metrics.json").read_text()) for i in (0, 2))
    assert m0 == m2 and m0["n_seeds"] == 2 and [r["seed"] for r in m0["seeds"]] == [0, 1]
    with open(d / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["COMPLETED", "FAILED", "COMPLETED"]
    assert "perception.sigma_min = 0.5" in rows[1]["error"]
    assert rows[0]["seeds"] == "2"
    assert float(rows[0]["min_true_h"]) == m0["summary"]["min_true_h"]["mean"]
    assert "3 jobs (3 calm_jax, 1 failed), 1 compilation of" in p.stdout
    assert "was not used" not in p.stdout


def test_summary_row_of_failed_job_has_its_error(capsys):
    """A FAILED job's error comes from Hydra's public JobReturn.return_value (which re-raises
    it); its "Error executing job" stderr line is not repeated (the sweeper prints it)."""
    from hydra.core.utils import JobReturn, JobStatus

    from hydra_plugins.calm_batched_launcher import summary

    err = schema.ConfigError(["perception.sigma_min = 0.5 > perception.sigma_max = 0.1"])
    failed = JobReturn(overrides=["perception.sigma_min=0.5"], status=JobStatus.FAILED)
    failed.return_value = err
    assert summary.job_error(failed) is err
    cfg = _compose(["perception.sigma_min=0.5"])
    row = summary.job_row(1, "perception.sigma_min=0.5", cfg, failed)
    assert row["status"] == "FAILED" and row["error"] == str(err)
    assert row["robot"] == "r0" and row["seeds"] == 1 and "min_true_h" not in row
    done = JobReturn(status=JobStatus.COMPLETED)
    done.return_value = {"robot": "r1", "min_true_h": 0.5, "certificate": ["p1", "p2"]}
    assert summary.job_error(done) is None
    row = summary.job_row(0, "", cfg, done)
    assert row["status"] == "COMPLETED" and "error" not in row
    assert row["robot"] == "r1" and row["min_true_h"] == 0.5 and row["certified"] is None
    assert row["certificate"] == "p1|p2"
    assert "Error executing job" not in capsys.readouterr().err


# -- Hydra's launcher contract suites (tasks that are not calm_jax apps) ---------------------


COMPAT_WARNINGS = [
    pytest.mark.filterwarnings("ignore::hydra.errors.Hydra14MigrationWarning"),
    pytest.mark.filterwarnings("ignore:Future Hydra versions will no longer change working"),
]


@pytest.mark.parametrize("launcher_name, overrides", [("batched", [])])
class TestBatchedLauncher(LauncherTestSuite):
    pytestmark = COMPAT_WARNINGS

    @pytest.fixture(autouse=True)
    def _compat_version_base(self):
        version.setbase("1.1")  # what these suites assume (hydra.job.chdir defaults to True)


@pytest.mark.parametrize(
    "launcher_name, overrides",
    [("batched", ["hydra/sweeper=calm", "hydra.sweeper.max_batch_size=2"])],
)
class TestCalmSweeperBatches(BatchedSweeperTestSuite):
    pytestmark = COMPAT_WARNINGS

    @pytest.fixture(autouse=True)
    def _compat_version_base(self):
        version.setbase("1.1")


@pytest.mark.parametrize(
    "task_launcher_cfg, extra_flags", [({}, ["-m", "hydra/launcher=batched"])]
)
class TestBatchedLauncherIntegration(IntegrationTestSuite):
    """Hydra's integration suite: each test runs a generated app in a fresh Python, which
    finds the launcher as an installed plugin."""

    pytestmark = [pytest.mark.subprocess]


# -- discovery ---------------------------------------------------------------------------------


@pytest.mark.subprocess
def test_plugins_discovered_after_install(tmp_path):
    """From outside the repo, Hydra finds both plugins, and scanning imports no jax and, of
    calm_jax, only its jax-free hand-off, provenance and results modules (the plugin modules
    stay light)."""
    code = (
        "import sys\n"
        "from hydra.core.plugins import Plugins\n"
        "from hydra.plugins.launcher import Launcher\n"
        "from hydra.plugins.sweeper import Sweeper\n"
        "p = Plugins.instance()\n"
        "print([c.__name__ for c in p.discover(Launcher) + p.discover(Sweeper)])\n"
        "light = {'calm_jax', 'calm_jax.run', 'calm_jax.run.handoff', 'calm_jax.run.provenance',\n"
        "         'calm_jax.io', 'calm_jax.io.files'}\n"
        "top = {m: m.split('.')[0] for m in sys.modules}\n"
        "print('heavy:', sorted(m for m, t in top.items() if t in ('jax', 'jaxlib')\n"
        "                       or (t == 'calm_jax' and m not in light)))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, text=True,
                       capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "BatchedLauncher" in r.stdout and "CalmSweeper" in r.stdout
    assert "ChunkedSubmititLauncher" in r.stdout
    assert "heavy: []" in r.stdout


def test_plugins_discovered_in_process():
    from hydra.core.plugins import Plugins
    from hydra.plugins.launcher import Launcher

    names = [c.__name__ for c in Plugins.instance().discover(Launcher)]
    assert "BatchedLauncher" in names
