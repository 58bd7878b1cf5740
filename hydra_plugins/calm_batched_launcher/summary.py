"""``summary.csv`` of a batched sweep: one row per calm_jax job (number, overrides, status, its
identifying fields, its metrics or, seeds > 1, their means over seeds, the failed
preconditions, the error of a FAILED job), written atomically. calm_jax is imported only when a
row is built (Hydra's plugin scan runs this module)."""

import contextlib
import csv
import io
from pathlib import Path
from typing import Any

from hydra.core.utils import JobReturn, JobStatus
from omegaconf import DictConfig

from calm_jax.io.files import write_atomic


def columns(objective: bool = False) -> list[str]:
    """The summary's columns, in order (``objective`` after the metrics when a job has one)."""
    from calm_jax.config import schema
    from calm_jax.run.report import METRIC_KEYS, identifying_fields

    return ["job", "overrides", "status", *identifying_fields(schema.Config()), "seeds",
            *METRIC_KEYS, *(["objective"] if objective else []), "certificate", "error"]


def job_error(ret: JobReturn) -> Exception | None:
    """The exception a FAILED job raised (None otherwise), via the public
    ``JobReturn.return_value``, which re-raises it (its "Error executing job" line on stderr is
    held back: the sweeper prints it once when it checks the job)."""
    if ret.status != JobStatus.FAILED:
        return None
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            ret.return_value  # noqa: B018 (re-raises the job's exception)
    except Exception as e:
        return e
    return None


def job_row(idx: int, overrides: str, task_config: DictConfig, ret: JobReturn,
            metrics: dict | None = None) -> dict[str, Any]:
    """A calm_jax job's row: metrics from its return value (COMPLETED, when it returned its
    metrics) or else the given ``metrics`` (precomputed or stored; None if there are none)."""
    from calm_jax.config import schema
    from calm_jax.run.report import METRIC_KEYS, identifying_fields

    ident_keys = list(identifying_fields(schema.Config()))
    row: dict[str, Any] = {"job": idx, "overrides": overrides, "status": ret.status.name}
    try:
        cfg = schema.to_config(task_config)
        row.update(identifying_fields(cfg))
        row["seeds"] = cfg.seeds
    except Exception:  # its task function raises this too: the row's error column says why
        pass
    if ret.status == JobStatus.COMPLETED and isinstance(ret.return_value, dict):
        metrics = ret.return_value
    if metrics is not None:
        if "objective" in metrics:
            row["objective"] = metrics["objective"]
        row.update({k: metrics[k] for k in ident_keys if k in metrics})
        if "summary" in metrics:  # seeds > 1: the means over seeds (certified: the certified
            # fraction), and every precondition that failed in some seed
            row.update({k: metrics["summary"][k]["mean"] for k in METRIC_KEYS})
            failed = {n for r in metrics["seeds"] for n in r.get("certificate", [])}
            row["certificate"] = "|".join(sorted(failed))
        else:
            row.update({k: metrics.get(k) for k in METRIC_KEYS})
            row["certificate"] = "|".join(metrics.get("certificate", []))
    if ret.status == JobStatus.FAILED:
        row["error"] = str(job_error(ret))
    return row


def write_summary(path: Path, rows: dict[int, dict]) -> Path:
    """Write the rows (by job number, ascending; None as empty) as CSV at path, atomically."""
    buf = io.StringIO()
    objective = any("objective" in r for r in rows.values())
    writer = csv.DictWriter(buf, fieldnames=columns(objective), extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    for idx in sorted(rows):
        writer.writerow({k: "" if v is None else v for k, v in rows[idx].items()})
    return write_atomic(path, buf.getvalue().encode())
