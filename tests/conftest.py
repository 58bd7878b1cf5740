"""Test configuration: float64, JAX footguns as errors, headless matplotlib, shared fixtures."""

import atexit
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# One persistent XLA cache per test session, fresh (as on a CI machine) and shared by the two
# xdist workers and every calm-jax subprocess the tests start, so a program compiled by one
# is loaded by the next; the user's ~/.cache/calm_jax is left alone. CALM_JAX_CACHE set by the
# caller wins (e.g. a folder kept between runs, or "off").
if "CALM_JAX_CACHE" not in os.environ:
    os.environ["CALM_JAX_CACHE"] = tempfile.mkdtemp(prefix="calm_jax_tests_xla_")
    atexit.register(shutil.rmtree, os.environ["CALM_JAX_CACHE"], True)

# One device per process, in-process and in every subprocess (a console script splits the CPU
# into a device per core otherwise): the test processes then compile the same programs, under
# the same cache keys (the device count and XLA_FLAGS are part of them), so each program is
# compiled once per session. tests/test_sharding.py sets its own counts to check the split.
os.environ.setdefault("CALM_JAX_HOST_DEVICES", "off")

# matplotlib's font cache is built here, once: on a fresh machine its first import builds it and,
# where that takes over 5 s (a loaded 2-core runner), logs "Matplotlib is building the font
# cache" to stderr, which in a calm-jax subprocess would break the tests that read its stderr.
import jax  # noqa: E402
import matplotlib.font_manager  # noqa: E402, F401
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
from calm_jax.run import runtime  # noqa: E402

runtime.enable_compilation_cache(os.environ["CALM_JAX_CACHE"])


COSTLIEST_FIRST = ("test_filter.py", "test_rollout.py", "test_resume.py", "test_hydra.py",
                   "test_filter_box.py", "test_sweepers.py", "test_diff.py", "test_sharding.py",
                   "test_env.py", "test_docs.py", "test_study.py", "test_guarantee.py",
                   "test_fuzz_config.py", "test_bench.py", "test_certificate.py")
"""Test files by their cost, costliest first (from the durations of a default-tier run); the others
follow in collection order."""


def pytest_collection_modifyitems(config, items):
    """Order the files by :data:`COSTLIEST_FIRST`: with ``--dist loadfile`` each worker takes
    the next file when it is free, so the long files start first and the run ends on short ones
    (a long file started last would leave the other core idle)."""
    rank = {name: i for i, name in enumerate(COSTLIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(autouse=True)
def _keep_the_sessions_process_state(monkeypatch):
    """A test that runs a command-line tool in-process (reproduce.main, bench.main, ...) leaves
    this process as it was: the session's compilation cache, XLA_FLAGS restored."""
    from calm_jax.run import runtime

    monkeypatch.setattr(runtime, "setup_process", lambda: None)
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


@pytest.fixture(scope="session")
def gap():
    from calm_jax.worlds.builders import gap_world

    return gap_world()


@pytest.fixture(scope="session")
def gap_tables(gap):
    from calm_jax.model.lipschitz import build_tables

    return build_tables(jax.random.key(0), gap, cell=0.5, n_pairs=32, n_global_pairs=4000)


CLI = shutil.which("calm-jax") or str(Path(sys.executable).parent / "calm-jax")
"""The installed console script (the real-install tests start it as a user would)."""
REFERENCE_SWEEP = ["robot=r0,r1,r2", "seed=0,1", "sim.horizon=1.0"]
"""The 6-job multirun that tests/test_hydra.py and tests/test_resume.py both check."""


@pytest.fixture(scope="session")
def reference_sweep(tmp_path_factory):
    """``calm-jax -m`` of :data:`REFERENCE_SWEEP` with the batched launcher, run once per
    test run: -> (its sweep folder, the CompletedProcess). The xdist workers share it: the
    first to ask runs it under a lock in their common temporary folder, the others read its
    folder and output. Tests must not modify the folder (copy it first)."""
    import fcntl
    import json

    root = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:  # (a worker's folder: its parent is the run's)
        root = root.parent
    d, record = root / "reference" / "sweep", root / "reference" / "process.json"
    d.parent.mkdir(exist_ok=True)
    with open(root / "reference.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not record.exists():
            p = subprocess.run([CLI, "-m", *REFERENCE_SWEEP, f"hydra.sweep.dir={d}"],
                               cwd=d.parent, text=True, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, timeout=300)
            record.write_text(json.dumps({"returncode": p.returncode, "stdout": p.stdout}))
    done = json.loads(record.read_text())
    return d, subprocess.CompletedProcess([CLI, "-m", *REFERENCE_SWEEP], **done)


def _loggers() -> list[logging.Logger]:
    """The root logger and every named one created so far."""
    named = logging.Logger.manager.loggerDict.values()
    return [logging.getLogger()] + [lg for lg in named if isinstance(lg, logging.Logger)]


@pytest.fixture
def run_app(monkeypatch):
    """Run the ``calm-jax`` Hydra app in this process (no JAX start-up or compile of a new
    process) with the given overrides: -> its exit code (0 when it returned). Hydra's global
    state and the logging set-up it makes are restored afterwards (its handlers write to this
    test's captured streams, closed when the test ends: a record logged to them later would
    print a "Logging error" traceback into another test's stderr)."""
    import copy

    from hydra.core.singleton import Singleton

    from calm_jax.cli import app
    from calm_jax.config import schema

    state = copy.deepcopy(Singleton.get_state())
    saved = {lg: (lg.handlers[:], lg.level, lg.propagate, lg.disabled) for lg in _loggers()}

    def run(*overrides: str) -> int:
        from hydra import version

        # (the app's version base, which importing it sets and a restore of Hydra's state by
        # an earlier test may have undone: else Hydra changes into each job's folder)
        version.setbase("1.3")
        monkeypatch.setattr(sys, "argv", ["calm-jax", *overrides])
        schema.register_configs()
        try:
            app._app()
        except SystemExit as e:
            return int(e.code or 0)
        return 0

    yield run
    Singleton.set_state(state)
    for lg in _loggers():  # (a logger created during the run keeps its level, loses handlers)
        handlers, level, propagate, disabled = saved.get(
            lg, ([], lg.level, lg.propagate, lg.disabled))
        for h in lg.handlers:
            if h not in handlers:
                h.close()
        lg.handlers[:] = handlers
        lg.setLevel(level)
        lg.propagate, lg.disabled = propagate, disabled
