"""``calm-jax`` runs in the test's own process, as the console script would run them.

:func:`console_run` takes the ``run_app`` and ``capsys`` fixtures of ``tests/conftest.py`` and
runs the ``calm-jax`` app (``"-m", ...`` for a multirun: the batched launcher, or any other)
with what differs from a console script's fresh process set as it would be there:

- x64 off (the console script's float32; the test session runs with x64 on), so its metrics
  equal a console-script sweep's bit for bit (e.g. the session's ``reference_sweep``);
- a fresh cache of the batched rollout (``fresh_compiles``, default on), so the sweep traces
  and compiles what a fresh process would: its "N compilations of the batched rollout" line
  does not depend on what the session compiled before. Off, the sweep may reuse programs
  compiled in this process (cheaper, for a test that does not count compilations);
- the working directory: the given folder (a subprocess's ``cwd``);
- Hydra's version base 1.3 (``run_app`` sets it, as importing the app does).

What a console script also does and this does not: the persistent XLA cache and the host
device split (``runtime.setup_process``; results are unaffected for sweeps under
``sharding.MIN_RUNS_PER_DEVICE`` runs per device, which stay on one device). Its output is
what the app printed and logged (stdout, then stderr), as one string: what a subprocess run
with ``stderr=STDOUT`` gives, up to the interleaving.

Nothing is left behind: the x64 setting, the rollout cache, the working directory and
``XLA_FLAGS`` are as before when it returns (checked); ``run_app`` restores Hydra's global
state and the logging set-up when the test ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
from pathlib import Path

import jax


@dataclasses.dataclass
class Run:
    """What a ``subprocess.run(..., stdout=PIPE, stderr=STDOUT, text=True)`` of the console
    script gives the tests: its exit code and its output."""

    returncode: int
    stdout: str


@contextlib.contextmanager
def fresh_rollout_cache():
    """Inside: the engine's batched rollout is a fresh per-signature cache (each signature is
    traced and compiled anew, as in a fresh process); the session's cache, with everything it
    compiled, is back afterwards."""
    from calm_jax.run import engine
    from calm_jax.sim import rollout

    saved = engine.batch_rollout
    engine.batch_rollout = functools.cache(rollout.batch_rollout.__wrapped__)
    try:
        yield
    finally:
        engine.batch_rollout = saved


def console_run(run_app, capsys, *overrides: str, cwd: Path,
                fresh_compiles: bool = True) -> Run:
    """``calm-jax *overrides`` run in this process as the console script would run it (see the
    module docstring), in folder ``cwd``; -> its exit code and output."""
    from calm_jax.run import engine

    capsys.readouterr()  # (drop what the test printed before)
    before = (os.getcwd(), jax.config.jax_enable_x64, engine.batch_rollout,
              os.environ.get("XLA_FLAGS"))
    with contextlib.ExitStack() as stack:
        stack.enter_context(contextlib.chdir(cwd))
        stack.enter_context(jax.enable_x64(False))
        if fresh_compiles:
            stack.enter_context(fresh_rollout_cache())
        code = run_app(*overrides)
    out = capsys.readouterr()
    after = (os.getcwd(), jax.config.jax_enable_x64, engine.batch_rollout,
             os.environ.get("XLA_FLAGS"))
    assert after == before, (before, after)
    return Run(code, out.out + out.err)
