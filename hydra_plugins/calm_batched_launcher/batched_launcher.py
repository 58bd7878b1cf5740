"""``hydra/launcher=batched``: run a whole Hydra sweep of calm_jax jobs as batched rollouts.

``launch`` composes every job's config exactly as Hydra's BasicLauncher does, hands all the
calm_jax job configs at once to :func:`calm_jax.run.engine.run_configs` (validation, grouping by
static signature, ONE jit-compiled vmapped rollout per group), then runs each job through
Hydra's own :func:`hydra.core.utils.run_job`, so every job folder still gets ``.hydra/``, its
log and ``metrics.json``, callbacks run, and the returned ``JobReturn`` objects are the usual
ones (an invalid job is FAILED with its ConfigError, the others COMPLETED). Each calm_jax job
runs inside :func:`calm_jax.run.handoff.offering` of its precomputed result, which its task function
takes by its resolved config's key (:func:`calm_jax.run.handoff.take`). After the jobs it writes
``summary.csv`` at ``hydra.sweep.dir`` (:mod:`.summary`) and logs how many compilations of the
batched rollout the sweep made and its wall time.

Resume (:mod:`.markers`): a job is complete when its folder holds ``metrics.json`` and the
marker ``complete.json``, written only AFTER the job COMPLETED, with the sha256 of the job's key
(:func:`calm_jax.run.engine.job_key` of its resolved config) and of its output files. Before
batching, every job whose marker matches is skipped ("N of M jobs already complete, skipped"):
it is not simulated again, but still goes through ``run_job`` with a task function that returns
its stored metrics without rewriting them. A sweep interrupted (Ctrl-C, kill) therefore resumes
when the SAME command is rerun with the same ``hydra.sweep.dir`` (Hydra's default one is
time-stamped: pass it explicitly); a job interrupted before its marker is recomputed. The job
identity is the resolved config and the code (calm_jax.run.provenance), so a code change
recomputes too. Options (``hydra.launcher.<name>=...``):

- ``rerun`` (default false): true recomputes every job, complete or not.
- ``summary_file`` (default ``summary.csv``; null: none), ``progress`` (default true).

Configs that are not calm_jax configs (Hydra's own launcher test suites, other apps) are not
precomputed (and never skipped): their task function just runs, as with the basic launcher.

Hydra's plugin scan imports this module: it imports only the jax-free ``calm_jax.run.handoff`` and
``calm_jax.io.files``; jax and the rest of calm_jax are imported when a sweep has calm_jax jobs.
"""

# no `from __future__ import annotations`: Hydra's plugin scan executes this module before
# it is in sys.modules, and dataclasses cannot resolve string annotations then.
import copy
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    configure_log,
    filter_overrides,
    run_job,
    setup_globals,
)
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from calm_jax.io.files import METRICS_FILE
from calm_jax.run import handoff, provenance
from hydra_plugins.calm_batched_launcher import markers, summary

log = logging.getLogger(__name__)

CALM_KEYS = ("world", "robot", "perception", "supervisor", "sim", "seed")
"""Top-level keys every calm_jax job config has (calm_jax.config.schema.Config)."""


@dataclass
class BatchedLauncherConf:
    _target_: str = "hydra_plugins.calm_batched_launcher.batched_launcher.BatchedLauncher"
    # file written at hydra.sweep.dir (one row per job); null: no summary
    summary_file: str | None = "summary.csv"
    # print calm_jax progress (tables, compile + run times) to stderr
    progress: bool = True
    # recompute every job, even those a previous run of the sweep completed
    rerun: bool = False


ConfigStore.instance().store(
    group="hydra/launcher", name="batched", node=BatchedLauncherConf, provider="calm_jax"
)


def is_calm_config(cfg: Any) -> bool:
    """Whether a composed task config (without ``hydra``) is a calm_jax job config."""
    if not isinstance(cfg, DictConfig):
        return False
    if not all(k in cfg for k in CALM_KEYS):
        return False
    try:
        world = cfg.get("world")
    except Exception:  # e.g. an interpolation that only resolves inside the job
        return False
    return isinstance(world, DictConfig) and "name" in world


@dataclass
class _Job:
    idx: int
    overrides: str  # the job's overrides, hydra.* filtered out
    sweep_config: DictConfig
    task_config: DictConfig | None = None  # resolved task config (calm_jax jobs only)
    out_dir: Path | None = None  # the job's folder (absolute; calm_jax jobs only)
    key: str | None = None  # calm_jax.run.engine.job_key of task_config
    result: Any = None  # calm_jax.run.engine.JobResult
    stored: dict | None = None  # metrics of a previous run that completed this job (skipped)


def _stored_task(metrics: dict, idx: int, out_dir: Path) -> TaskFunction:
    """Task function of a skipped job: what its stored metrics say it returned (its objective,
    or the metrics), files left untouched."""
    def task(cfg: DictConfig) -> Any:
        from calm_jax.run.report import returned_value

        log.info(f"job {idx}: complete from an earlier run ({out_dir / METRICS_FILE}), skipped")
        return returned_value(metrics)

    return task


class BatchedLauncher(Launcher):
    where = "locally"  # (for the log: where the batched rollouts run)

    def __init__(self, summary_file: str | None = "summary.csv", progress: bool = True,
                 rerun: bool = False) -> None:
        super().__init__()
        self.summary_file = summary_file
        self.progress = progress
        self.rerun = bool(rerun)
        self.config: DictConfig | None = None
        self.task_function: TaskFunction | None = None
        self.hydra_context: HydraContext | None = None
        self._rows: dict[int, dict] = {}  # summary rows of every batch launched so far
        self._engine = None  # calm_jax.run.engine.Engine, shared by this launcher's batches

    def setup(
        self,
        *,
        hydra_context: HydraContext,
        task_function: TaskFunction,
        config: DictConfig,
    ) -> None:
        self.config = config
        self.hydra_context = hydra_context
        self.task_function = task_function

    # -- composition ----------------------------------------------------------------------

    def _compose(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
                 ) -> list[_Job]:
        assert self.hydra_context is not None and self.config is not None
        jobs = []
        for i, overrides in enumerate(job_overrides):
            idx = initial_job_idx + i
            lst = " ".join(filter_overrides(overrides))
            log.info(f"\t#{idx} : {lst}")
            sweep_config = self.hydra_context.config_loader.load_sweep_config(
                self.config, list(overrides)
            )
            with open_dict(sweep_config):
                sweep_config.hydra.job.id = idx
                sweep_config.hydra.job.num = idx
            jobs.append(_Job(idx, lst, sweep_config))
        return jobs

    @staticmethod
    def _output_dir(sweep_config: DictConfig) -> Path:
        """The job's folder as run_job makes it: hydra.sweep.dir / hydra.sweep.subdir."""
        out = str(OmegaConf.select(sweep_config, "hydra.sweep.dir"))
        out = os.path.join(out, str(OmegaConf.select(sweep_config, "hydra.sweep.subdir")))
        return Path(os.path.abspath(out))

    @staticmethod
    def _resolved_task_config(sweep_config: DictConfig) -> tuple[DictConfig, Path] | None:
        """The job's task config (what run_job hands the task function: the config without
        ``hydra``), with interpolations resolved under the job's own HydraConfig (runtime
        output_dir set as run_job sets it), so it maps to the same calm_jax job key, and the
        job's folder. None if it is not a calm_jax config or cannot be resolved here."""
        task = copy.deepcopy(sweep_config)
        with read_write(task), open_dict(task):
            del task["hydra"]
        if not is_calm_config(task):
            return None
        hc = HydraConfig.instance()
        orig = hc.cfg
        try:
            cfg = copy.deepcopy(sweep_config)
            out = BatchedLauncher._output_dir(cfg)
            with read_write(cfg.hydra.runtime), open_dict(cfg.hydra.runtime):
                cfg.hydra.runtime.output_dir = str(out)
            hc.set_config(cfg)
            return OmegaConf.create(OmegaConf.to_container(task, resolve=True)), out
        except Exception as e:  # unresolvable here: the task function runs it on its own
            log.warning(f"job {sweep_config.hydra.job.num}: not batched ({e})")
            return None
        finally:
            hc.cfg = orig

    # -- launch ---------------------------------------------------------------------------

    def launch(
        self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
    ) -> Sequence[JobReturn]:
        setup_globals()
        assert self.hydra_context is not None
        assert self.config is not None
        assert self.task_function is not None

        t_start = time.perf_counter()
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        log.info(f"Launching {len(job_overrides)} jobs {self.where}, batched")
        jobs = self._compose_resolved(job_overrides, initial_job_idx)
        calm = [j for j in jobs if j.task_config is not None]
        engine, compiles_before, n_skipped = self._batch(calm, len(jobs)) if calm else (None, 0, 0)
        runs = self._run_all(jobs, sweep_dir)
        if calm:
            self._log_sweep(engine.compile_count() - compiles_before,
                            time.perf_counter() - t_start, sweep_dir, jobs, runs, calm, n_skipped)
        return runs

    def _compose_resolved(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
                          ) -> list[_Job]:
        """The composed jobs, each calm_jax one with its resolved task config and folder."""
        jobs = self._compose(job_overrides, initial_job_idx)
        for job in jobs:
            resolved = self._resolved_task_config(job.sweep_config)
            if resolved is not None:
                job.task_config, job.out_dir = resolved
        return jobs

    def _batch(self, calm: list[_Job], n_jobs: int) -> tuple[Any, int, int]:
        """Key every calm_jax job, skip those complete (unless ``rerun``), precompute the rest
        in one batched call; -> (the engine module, its compile count before, n skipped)."""
        from calm_jax.run import engine  # heavy (jax): only when there is calm_jax work

        compiles_before = engine.compile_count()
        for job in calm:
            try:
                job.key = engine.job_key(job.task_config)
            except Exception as e:  # its task function raises it again: its job FAILS
                log.warning(f"job {job.idx}: not batched ({e})")
        n_skipped = 0
        if not self.rerun:
            n_skipped = self._find_complete(calm)
            if n_skipped:
                log.info(f"{n_skipped} of {n_jobs} jobs already complete, skipped "
                         "(hydra.launcher.rerun=true recomputes them)")
        todo = [j for j in calm if j.stored is None and j.key is not None]
        if todo:
            self._precompute(engine, todo)
        return engine, compiles_before, n_skipped

    def _run_all(self, jobs: list[_Job], sweep_dir: Path) -> list[JobReturn]:
        """Run every job in order through run_job; Ctrl-C logs how to resume, then re-raises."""
        assert self.config is not None
        runs: list[JobReturn] = []
        try:
            for job in jobs:
                runs.append(self._run_one(job))
                configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        except KeyboardInterrupt:
            log.warning(f"Interrupted after {len(runs)} of {len(jobs)} jobs; every job folder "
                        "holds either its complete results or none: rerun the same command "
                        f"(hydra.sweep.dir={sweep_dir}) to run only the jobs not yet complete")
            raise
        return runs

    def _log_sweep(self, compiles: int, wall: float, sweep_dir: Path, jobs: list[_Job],
                   runs: Sequence[JobReturn], calm: list[_Job], n_skipped: int) -> None:
        """Write the summary, then log the sweep's one-line account."""
        summary_path = self._write_summary(sweep_dir, jobs, runs)
        n_failed = sum(r.status == JobStatus.FAILED for r in runs)
        log.info(
            f"Batched sweep: {len(jobs)} jobs ({len(calm)} calm_jax, {n_failed} failed"
            + (f", {n_skipped} already complete" if n_skipped else "") + "), "
            f"{compiles} compilation{'s' if compiles != 1 else ''} of the batched rollout, "
            f"wall time {wall:.1f} s"
            + (f", summary {summary_path}" if summary_path else "")
        )

    def _find_complete(self, calm: list[_Job]) -> int:
        """Set ``stored`` of every job a previous run completed; -> how many."""
        n = 0
        for job in calm:
            if job.key is None:
                continue
            record = bool(OmegaConf.select(job.task_config, "sim.record", default=False))
            job.stored = markers.stored_metrics(job.out_dir, job.key, record,
                                                provenance.code_identity())
            n += job.stored is not None
        return n

    def _run_one(self, job: _Job) -> JobReturn:
        """Run one job through Hydra's run_job: a skipped job returns its stored metrics; any
        other calm_jax job loses its old marker first, runs with its precomputed result on
        offer (per job, so identical jobs, e.g. every one-at-a-time axis at its default value,
        each find theirs) and gets a new marker once COMPLETED."""
        if job.stored is not None:
            return self._run_job(job, _stored_task(job.stored, job.idx, job.out_dir))
        if job.key is None:  # not a calm_jax job, or no key: its task function runs it alone
            return self._run_job(job, self.task_function)
        markers.unmark(job.out_dir)
        if job.result is None:
            ret = self._run_job(job, self.task_function)
        else:
            with handoff.offering(job.key, job.result) as offer:
                ret = self._run_job(job, self.task_function)
            if not offer.taken and ret.status == JobStatus.COMPLETED:
                log.warning(f"job {job.idx}: its precomputed result was not used (the task "
                            "config differs from the one batched); it ran on its own")
        if ret.status == JobStatus.COMPLETED:
            markers.mark_complete(job.out_dir, job.key, job.idx, job.overrides,
                                  provenance.code_identity())
        return ret

    def _run_job(self, job: _Job, task_function: TaskFunction) -> JobReturn:
        return run_job(
            hydra_context=self.hydra_context,
            task_function=task_function,
            config=job.sweep_config,
            job_dir_key="hydra.sweep.dir",
            job_subdir_key="hydra.sweep.subdir",
        )

    def _precompute(self, engine, calm: list[_Job]) -> None:
        from calm_jax.run import runtime

        progress = runtime.default_progress if self.progress else None
        if self._engine is None:  # one engine for every batch (a sweeper's trials): a later,
            self._engine = engine.Engine()  # smaller batch reuses a compiled size
        try:
            results = self._engine.run_configs([j.task_config for j in calm], progress=progress)
        except Exception:  # a library failure: let every task function run its own job
            log.exception("batched precompute failed; running the jobs one by one")
            return
        for job, res in zip(calm, results, strict=True):
            job.result = res

    def _write_summary(self, sweep_dir: Path, jobs: list[_Job], runs: Sequence[JobReturn]
                       ) -> Path | None:
        """summary.csv with the rows of every batch launched so far; -> its path (or None)."""
        if not self.summary_file:
            return None
        for job, ret in zip(jobs, runs, strict=True):
            if job.task_config is not None:
                metrics = job.stored
                if metrics is None and job.result is not None and job.result.error is None:
                    metrics = job.result.metrics
                self._rows[job.idx] = summary.job_row(job.idx, job.overrides, job.task_config,
                                                      ret, metrics)
        return summary.write_summary(sweep_dir / self.summary_file, self._rows)
