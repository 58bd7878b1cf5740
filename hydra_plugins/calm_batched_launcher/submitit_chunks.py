"""``hydra/launcher=batched_submitit_slurm`` (or ``batched_submitit_local``): the batched
launcher, with the rollouts sent to a cluster through submitit in chunks.

Jobs are validated and grouped by their compiled signature (:func:`calm_jax.config.lower.group_key`)
here, each group is split into chunks of at most ``chunk_size`` Hydra jobs, and each chunk is
ONE submitit job (a Slurm array task) that runs :func:`calm_jax.run.engine.run_configs` on its node:
one batched rollout, one compilation per chunk, on the node's accelerator where it has one
(``gpus_per_node``). The results come back pickled; every Hydra job then runs here as with
``hydra/launcher=batched`` (its ``.hydra/``, ``metrics.json`` and resume marker in its folder,
the JobReturns in job order, ``summary.csv``). Resume and ``rerun`` work the same way: only
jobs not yet complete are submitted.

Parameters follow hydra-submitit-launcher's keys (``timeout_min``, ``cpus_per_task``,
``gpus_per_node``, ``tasks_per_node``, ``mem_gb``, ``nodes``, ``name``, ``partition``, ``qos``,
``comment``, ``constraint``, ``exclude``, ``gres``, ``array_parallelism``, ``setup``,
``additional_parameters``) plus ``chunk_size``. Needs the slurm extra
(``pip install 'calm-jax[slurm]'``).
"""

# no `from __future__ import annotations`: Hydra's plugin scan executes this module before
# it is in sys.modules, and dataclasses cannot resolve string annotations then.
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore

from hydra_plugins.calm_batched_launcher.batched_launcher import (
    BatchedLauncher,
    BatchedLauncherConf,
)

log = logging.getLogger(__name__)


@dataclass
class BatchedSubmititConf(BatchedLauncherConf):
    _target_: str = ("hydra_plugins.calm_batched_launcher.submitit_chunks."
                     "ChunkedSubmititLauncher")
    executor: str = "slurm"  # slurm, or local (subprocesses on this machine: tests, debugging)
    chunk_size: int = 1024  # Hydra jobs per submitted chunk (one batched rollout each)
    submitit_folder: str = "${hydra.sweep.dir}/.submitit/%j"
    timeout_min: int = 60
    cpus_per_task: int | None = None
    gpus_per_node: int | None = None
    tasks_per_node: int = 1
    mem_gb: int | None = None
    nodes: int = 1
    name: str = "${hydra.job.name}"
    partition: str | None = None
    qos: str | None = None
    comment: str | None = None
    constraint: str | None = None
    exclude: str | None = None
    gres: str | None = None
    array_parallelism: int = 256
    setup: list[str] | None = None  # shell lines run before each chunk (module load, ...)
    additional_parameters: dict[str, Any] = field(default_factory=dict)


@dataclass
class BatchedSubmititLocalConf(BatchedSubmititConf):
    executor: str = "local"


ConfigStore.instance().store(group="hydra/launcher", name="batched_submitit_slurm",
                             node=BatchedSubmititConf, provider="calm_jax")
ConfigStore.instance().store(group="hydra/launcher", name="batched_submitit_local",
                             node=BatchedSubmititLocalConf, provider="calm_jax")

SLURM_ONLY = ("partition", "qos", "comment", "constraint", "exclude", "gres",
              "array_parallelism", "additional_parameters")
"""Keys passed to Slurm only (as ``slurm_<key>``); the others are submitit's shared ones."""


def run_chunk(cfgs: list) -> tuple[list, int]:
    """On the node: one batched call of every job of a chunk; -> (their JobResults, how many
    times this process compiled the batched rollout)."""
    from calm_jax.run import runtime

    runtime.setup_process()
    from calm_jax.run import engine

    results = engine.run_configs(cfgs, progress=runtime.default_progress)
    return results, engine.compile_count()


def chunks_of(cfgs: list, chunk_size: int) -> tuple[list[list[int]], dict[int, Any]]:
    """Configs split into chunks of at most chunk_size valid jobs that share a group key (so a
    chunk is one compiled call, :func:`calm_jax.run.engine.group_jobs`); -> (chunks of indices into
    cfgs, {index: JobResult} of the invalid ones)."""
    from calm_jax.run.engine import group_jobs

    groups, invalid = group_jobs(cfgs)
    chunks = [[job.index for job in g[lo:lo + chunk_size]] for g in groups.values()
              for lo in range(0, len(g), chunk_size)]
    return chunks, invalid


class ChunkedSubmititLauncher(BatchedLauncher):
    where = "through submitit, in chunks"

    def __init__(self, executor: str = "slurm", chunk_size: int = 1024,
                 submitit_folder: str = ".submitit/%j", summary_file: str | None = "summary.csv",
                 progress: bool = True, rerun: bool = False, setup: list[str] | None = None,
                 **params: Any) -> None:
        super().__init__(summary_file=summary_file, progress=progress, rerun=rerun)
        if executor not in ("slurm", "local"):
            raise ValueError(f"hydra.launcher.executor = {executor!r}: one of slurm, local")
        if not (isinstance(chunk_size, int) and chunk_size >= 1):
            raise ValueError(f"hydra.launcher.chunk_size = {chunk_size!r}: an integer >= 1")
        self.executor = executor
        self.chunk_size = chunk_size
        self.folder = submitit_folder
        self.setup_lines = list(setup or [])
        self.params = params

    def _executor_parameters(self) -> dict[str, Any]:
        out = {}
        for k, v in self.params.items():
            if k in SLURM_ONLY:
                out[f"slurm_{k}"] = dict(v) if k == "additional_parameters" else v
            else:
                out[k] = v
        if self.setup_lines:
            out[f"{self.executor}_setup"] = self.setup_lines
        return out

    def _precompute(self, sweep, calm: list) -> None:
        try:
            import submitit
        except ImportError as e:  # (selected in a config file: the command line checks its own)
            from calm_jax.cli.extras import hint

            raise ImportError(hint(f"hydra/launcher=batched_submitit_{self.executor}",
                                   "slurm")) from e

        from calm_jax.config import schema

        cfgs = [schema.to_config(j.task_config) for j in calm]
        chunks, invalid = chunks_of(cfgs, self.chunk_size)
        for i, res in invalid.items():
            calm[i].result = res
        if not chunks:
            return
        ex = submitit.AutoExecutor(folder=self.folder, cluster=self.executor)
        ex.update_parameters(**self._executor_parameters())
        t0 = time.perf_counter()
        with ex.batch():
            handles = [ex.submit(run_chunk, [cfgs[i] for i in chunk]) for chunk in chunks]
        log.info(f"Submitted {len(chunks)} chunk(s) of at most {self.chunk_size} jobs "
                 f"({self.executor}: {', '.join(str(h.job_id) for h in handles)}); "
                 f"logs in {self.folder}")
        from calm_jax.run.engine import JobResult

        compiles = []
        for chunk, handle in zip(chunks, handles, strict=True):
            try:
                results, n_compiles = handle.result()
            except Exception as e:  # the chunk's jobs FAIL with this error, the others go on
                log.error(f"chunk {handle.job_id} failed ({len(chunk)} jobs): {e}")
                results = [JobResult(error=RuntimeError(
                    f"submitit chunk {handle.job_id} failed: {e}"))] * len(chunk)
                n_compiles = None
            compiles.append(n_compiles)
            for i, res in zip(chunk, results, strict=True):
                calm[i].result = res
        log.info(f"{len(chunks)} chunk(s) done in {time.perf_counter() - t0:.1f} s; "
                 f"compilations per chunk: {compiles}")
