"""Resume and skip in the batched launcher: an interrupted sweep loses nothing.

Every sweep is the same 6-job multirun (1 s horizon). The session's reference sweep
(``reference_sweep``, the ``calm-jax`` console script) runs once; the other tests copy its folder
or start their own and compare every ``metrics.json`` with it (the run is deterministic, so equal
means bit-identical floats). The console script runs what needs a process of its own: the
sweeps that are killed (SIGKILL) and interrupted (SIGINT), the edited copy of the code, and
``rerun=true`` (the reference's program, loaded from the session's XLA cache); the other reruns
run in this process as the console script runs them (tests/helpers/sweeps.py).

Cost (2 cores): about 40 s by default: the reference sweep ~25 s (where no other file ran it
first) and the in-process rerun ~11 s; the interrupted sweep (~35-45 s, three sweeps), rerun=true
(~20 s) and the edited copy (~15 s) are ``slow`` (CI runs them).
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REFERENCE_SWEEP
from helpers.sweeps import console_run

from calm_jax.run.report import METRIC_KEYS

CLI = shutil.which("calm-jax") or str(Path(sys.executable).parent / "calm-jax")
ARGS = REFERENCE_SWEEP
N_JOBS = 6
MARKER = "complete.json"
DESIGN_KEYS = set(METRIC_KEYS) | {"world", "robot", "seed"}
TIMEOUT = 300


def _sweep(d: Path, *extra: str, env=None) -> subprocess.CompletedProcess:
    """The sweep into d by the installed console script (a subprocess)."""
    return subprocess.run([CLI, "-m", *ARGS, f"hydra.sweep.dir={d}", *extra], cwd=d.parent,
                          text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          timeout=TIMEOUT, env=env)


def _sweep_here(run_app, capsys, d: Path, *extra: str, fresh_compiles: bool = True):
    """The same sweep run in this process as the console script runs it (float32; by default
    a fresh rollout cache, so its compilations are a fresh process's): -> its exit code and
    output (``.returncode``, ``.stdout``)."""
    return console_run(run_app, capsys, "-m", *ARGS, f"hydra.sweep.dir={d}", *extra,
                       cwd=d.parent, fresh_compiles=fresh_compiles)


def _metrics(d: Path) -> dict[int, dict]:
    return {i: json.loads((d / str(i) / "metrics.json").read_text()) for i in range(N_JOBS)}


def _mtimes(d: Path, jobs, names=("metrics.json", MARKER)) -> dict:
    return {(i, n): (d / str(i) / n).stat().st_mtime_ns for i in jobs for n in names}


def _summary(d: Path) -> list[dict]:
    with open(d / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference(reference_sweep) -> tuple[Path, dict[int, dict]]:
    """The session's uninterrupted reference sweep (of ARGS): -> (its folder, its metrics per
    job)."""
    d, p = reference_sweep
    assert p.returncode == 0, p.stdout
    assert "already complete" not in p.stdout
    ms = _metrics(d)
    assert all(DESIGN_KEYS <= set(m) for m in ms.values())
    assert all((d / str(i) / MARKER).is_file() for i in range(N_JOBS))
    return d, ms


def _copy(reference, tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    shutil.copytree(reference[0], d)  # copy2: mtimes kept
    return d


@pytest.mark.subprocess  # (the reference sweep; the rerun runs in-process)
def test_rerun_skips_complete_jobs_and_recomputes_the_others(reference, tmp_path, run_app,
                                                              capsys):
    d = _copy(reference, tmp_path, "a")
    for i in (1, 4):
        (d / str(i) / "metrics.json").unlink()
        (d / str(i) / MARKER).unlink()
    kept = [0, 2, 3, 5]
    before = _mtimes(d, kept)
    p = _sweep_here(run_app, capsys, d)
    assert p.returncode == 0, p.stdout
    assert "4 of 6 jobs already complete, skipped" in p.stdout
    for i in kept:
        assert f"job {i}: complete from an earlier run" in p.stdout
    for i in (1, 4):
        assert f"job {i}: complete from an earlier run" not in p.stdout
    assert "6 jobs (6 calm_jax, 0 failed, 4 already complete), 1 compilation" in p.stdout
    assert _mtimes(d, kept) == before  # the skipped jobs' files were not rewritten
    assert _metrics(d) == reference[1]  # the two recomputed in a batch of 2: bit-identical
    rows = _summary(d)
    assert [r["job"] for r in rows] == [str(i) for i in range(N_JOBS)]
    assert all(r["status"] == "COMPLETED" for r in rows)
    for i, r in enumerate(rows):
        assert float(r["min_true_h"]) == reference[1][i]["min_true_h"]
        assert r["robot"] == reference[1][i]["robot"]


@pytest.mark.slow  # (about 20 s: rerun=true by the console script; CI runs -m slow)
@pytest.mark.subprocess  # (the reference sweep, and rerun=true by the console script)
def test_complete_sweep_is_skipped_and_rerun_true_recomputes_everything(reference, tmp_path,
                                                                        run_app, capsys):
    d = _copy(reference, tmp_path, "c")
    before = _mtimes(d, range(N_JOBS))
    p = _sweep_here(run_app, capsys, d)
    assert p.returncode == 0, p.stdout
    assert "6 of 6 jobs already complete, skipped" in p.stdout
    assert "0 compilations of the batched rollout" in p.stdout
    assert _mtimes(d, range(N_JOBS)) == before
    assert len(_summary(d)) == N_JOBS

    # (the console script: its one compilation is the reference's program, which it loads from
    # the session's XLA cache; in-process it would be compiled anew, ~2x the time)
    p = _sweep(d, "hydra.launcher.rerun=true")
    assert p.returncode == 0, p.stdout
    assert "already complete" not in p.stdout
    assert "6 jobs (6 calm_jax, 0 failed), 1 compilation" in p.stdout
    after = _mtimes(d, range(N_JOBS))
    assert all(after[k] != before[k] for k in before)  # every file rewritten
    assert _metrics(d) == reference[1]


@pytest.mark.slow  # (about 15 s: the sweep by an edited copy of the code; CI runs -m slow)
@pytest.mark.subprocess
def test_a_code_change_recomputes_complete_jobs(reference, tmp_path):
    """The marker records the code's identity: the same sweep run by an edited copy of
    calm_jax (first on PYTHONPATH) recomputes every complete job, to the same metrics (the
    edit is a comment), and its markers name the other sources. (A console script: which
    sources a process imported is the process's own.)"""
    repo = Path(__file__).resolve().parent.parent
    src = tmp_path / "src"
    shutil.copytree(repo / "calm_jax", src / "calm_jax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(repo / "conf", src / "conf")
    with open(src / "calm_jax" / "filter.py", "a") as f:
        f.write("\n# an edit that changes no result\n")
    d = _copy(reference, tmp_path, "code")
    p = _sweep(d, env=dict(os.environ, PYTHONPATH=str(src)))
    assert p.returncode == 0, p.stdout
    assert "already complete" not in p.stdout
    assert "6 jobs (6 calm_jax, 0 failed), 1 compilation" in p.stdout
    assert _metrics(d) == reference[1]
    old = json.loads((reference[0] / "0" / MARKER).read_text())["code"]
    new = json.loads((d / "0" / MARKER).read_text())["code"]
    assert new["version"] == old["version"] and new["sources_sha256"] != old["sources_sha256"]


def _assert_no_partial_results(d: Path) -> int:
    """Every job folder holds no metrics.json or a whole one; -> how many are marked complete."""
    n_marked = 0
    for i in range(N_JOBS):
        m = d / str(i) / "metrics.json"
        if m.exists():
            metrics = json.loads(m.read_text())  # never half-written
            assert DESIGN_KEYS <= set(metrics), (i, DESIGN_KEYS - set(metrics))
        marker = d / str(i) / MARKER
        if marker.exists():
            assert m.exists()
            assert set(json.loads(marker.read_text())) >= {"job_key_sha256", "files"}
            n_marked += 1
    return n_marked


def _interrupt(d: Path, log: Path, sig: int, trigger, mid_sweep, attempts: int = 5) -> str:
    """Start the sweep into d, send sig once ``trigger()`` holds (polled while it runs);
    -> its output. The signal must land while jobs remain (``mid_sweep()`` after the attempt).
    On a loaded machine the poll can miss that moment (the batched launcher writes its jobs
    within milliseconds), so then d is restored to its state before the attempt and the sweep
    is interrupted again, up to ``attempts`` times. Whatever the moment, no job folder may
    hold partial results (checked after every attempt)."""
    snap = d.with_name(d.name + ".before")
    if d.exists():
        shutil.copytree(d, snap)
    for _ in range(attempts):
        out, landed = _interrupt_once(d, log, sig, trigger)
        _assert_no_partial_results(d)
        if landed and mid_sweep():
            shutil.rmtree(snap, ignore_errors=True)
            return out
        shutil.rmtree(d)
        if snap.exists():
            shutil.copytree(snap, d)
    raise AssertionError(f"the signal never landed mid-sweep in {attempts} attempts:\n{out}")


_SIGINT_DEFAULT_EXEC = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                        "os.execv(sys.argv[1], sys.argv[1:])")
"""A Python that sets SIGINT to its default, then becomes the command in its arguments (the
same process: the signals sent to it reach that command, which keeps the default). Not
``preexec_fn``: that forks this process, whose JAX threads may be running, and runs Python
in the child before exec."""


def _interrupt_once(d: Path, log: Path, sig: int, trigger) -> tuple[str, bool]:
    """One attempt of :func:`_interrupt`; -> (its output, whether the signal landed)."""
    with open(log, "w") as f:
        # (the child takes Ctrl-C as a terminal user's sweep would, even where this test runs
        # as a background job, whose children inherit SIGINT ignored)
        proc = subprocess.Popen([sys.executable, "-c", _SIGINT_DEFAULT_EXEC, CLI, "-m", *ARGS,
                                 f"hydra.sweep.dir={d}"], cwd=d.parent,
                                stdout=f, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + TIMEOUT
            sent = False
            while proc.poll() is None and time.monotonic() < deadline:
                if d.is_dir() and trigger():
                    proc.send_signal(sig)
                    sent = True
                    break
                time.sleep(0.002)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    return log.read_text(), sent and rc != 0


@pytest.mark.slow  # (about 35-45 s: three sweeps, two of them killed processes; CI runs -m slow)
@pytest.mark.subprocess
def test_interrupted_sweep_resumes_to_the_same_results(reference, tmp_path, run_app, capsys):
    """kill -9 as soon as the first metrics.json lands; rerun, Ctrl-C (SIGINT) as soon as
    that rerun completes a job (both real console-script processes, really signalled); rerun
    to completion (in-process: what it resumes from is on disk): every job equals the
    reference."""
    d = tmp_path / "interrupted"
    _interrupt(d, tmp_path / "kill.log", signal.SIGKILL,
               lambda: any(d.glob("*/metrics.json")),
               lambda: _assert_no_partial_results(d) < N_JOBS)
    n_marked = _assert_no_partial_results(d)
    assert n_marked < N_JOBS, "the signal landed after the last job"

    marked = set(d.glob(f"*/{MARKER}"))
    out = _interrupt(d, tmp_path / "int.log", signal.SIGINT,
                     lambda: bool(set(d.glob(f"*/{MARKER}")) - marked),
                     lambda: len(marked) < _assert_no_partial_results(d) < N_JOBS)
    if n_marked:
        assert f"{n_marked} of 6 jobs already complete, skipped" in out, out
    assert "Interrupted after" in out, out
    n_marked = _assert_no_partial_results(d)
    assert len(marked) < n_marked < N_JOBS, (marked, n_marked)

    p = _sweep_here(run_app, capsys, d, fresh_compiles=False)  # (counts no compilation)
    assert p.returncode == 0, p.stdout
    assert f"{n_marked} of 6 jobs already complete, skipped" in p.stdout
    assert _assert_no_partial_results(d) == N_JOBS
    assert not list(d.glob("*/.*.tmp"))  # a killed writer's temporary files are gone
    assert _metrics(d) == reference[1]  # bit-identical to the uninterrupted sweep
    assert len(_summary(d)) == N_JOBS
