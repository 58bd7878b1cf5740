"""A study's shards: chunks of worlds whose rows are kept on disk, so a study resumes and
spreads over processes or a cluster.

Shard i is the study's chunk i (worlds ``i * chunk_worlds`` to ``(i + 1) * chunk_worlds - 1``,
:mod:`calm_jax.run.study`). Its file ``shards/shard-<i>.json`` under the study's output folder
holds its rows, the worlds that could not be built and the shard's timing, with the sha256 of
the study's key (the base config and the study settings that change a row) and the identity of
the code (:func:`calm_jax.run.provenance.code_identity`). It is written atomically once the
shard is done, so a file that exists is complete; a rerun loads every shard whose key and code
still match and computes the others (a changed config or code recomputes, as sweeps do).
Floats round-trip exactly through JSON (``repr``), so the merged ``runs.csv`` of a resumed or
sharded study is byte-identical to one process's.

Launchers (``study.launcher``): ``local`` computes the missing shards in this process, one
after the other; ``submitit_local`` and ``submitit_slurm`` send each missing shard to
submitit as one job of a job array (``study.workers`` at a time; ``study.submitit``: extra
``update_parameters`` keys, e.g. ``slurm_partition``, ``timeout_min``, ``gpus_per_node``) and
merge here once all are done. They need the slurm extra (``pip install 'calm-jax[slurm]'``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from calm_jax.config import schema
from calm_jax.io.files import write_json
from calm_jax.run.engine import job_key
from calm_jax.run.provenance import code_identity

LAUNCHERS = ("local", "submitit_local", "submitit_slurm")
"""``study.launcher``: where the missing shards run."""
CLUSTERS = {"submitit_local": "local", "submitit_slurm": "slurm"}
"""submitit's cluster of each submitit launcher."""
SHARD_DIR = "shards"
_NOT_KEYED = ("out", "figure", "launcher", "workers", "submitit")
"""Study settings that do not change a row (where and how the shards run)."""


def study_key(base: schema.Config, sc: schema.StudyConf) -> str:
    """The identity of a study's rows (sha256 hex): its base config and its row-changing
    settings."""
    study = {k: v for k, v in dataclasses.asdict(sc).items() if k not in _NOT_KEYED}
    key = json.dumps({"base": job_key(base), "study": study}, sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class ShardStore:
    """The shard files of one study under ``out/shards``."""

    out: Path
    key_sha256: str

    def path(self, i: int) -> Path:
        return Path(self.out) / SHARD_DIR / f"shard-{i:05d}.json"

    def load(self, i: int) -> dict | None:
        """Shard i's stored result if a previous run completed it with this key and this
        code; else None (also for a missing or corrupt file)."""
        try:
            data = json.loads(self.path(i).read_text())
            ok = data["key_sha256"] == self.key_sha256 and data["code"] == code_identity()
            return data["result"] if ok else None
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def save(self, i: int, result: dict) -> None:
        """Write shard i's result (atomically: the file exists only complete)."""
        write_json(self.path(i), {"key_sha256": self.key_sha256, "code": code_identity(),
                                  "result": result})


def submit(missing: list[int], task: Callable[[int], None], sc: schema.StudyConf,
           folder: Path, say: Callable[[str], None]) -> None:
    """Run ``task(i)`` for every missing shard as one submitit job array and wait for all
    (a failed shard raises after the others finished; the finished ones stay on disk)."""
    import submitit  # (the slurm extra; calm_jax.run.study checks it before any work)

    cluster = CLUSTERS[sc.launcher]
    ex = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
    params = {"slurm_array_parallelism": sc.workers} if cluster == "slurm" else {}
    ex.update_parameters(name="calm-jax-study", **params, **dict(sc.submitit))
    step = sc.workers if cluster == "local" else len(missing)  # (local runs a whole array)
    for start in range(0, len(missing), step):
        batch = missing[start:start + step]
        jobs = ex.map_array(task, batch)
        say(f"study: {len(batch)} shard(s) sent to submitit ({sc.launcher}, logs in {folder})")
        errors = []
        for i, job in zip(batch, jobs, strict=True):
            try:
                job.result()
            except Exception as e:  # noqa: BLE001 (reported with its shard, then raised)
                errors.append(f"shard {i}: {e}")
        if errors:
            raise RuntimeError("study: shards failed on submitit: " + "; ".join(errors))
