"""Resume markers of the batched launcher: pure functions of a job folder (no Hydra).

A job's folder is complete when it holds ``metrics.json`` and the marker ``complete.json``,
written (atomically, by :func:`calm_jax.io.files.write_atomic`) only after the job COMPLETED. The
marker records the sha256 of the job's key (:func:`calm_jax.run.engine.job_key` of its resolved
config), the identity of the code that computed it (:func:`calm_jax.run.provenance.code_identity`:
the package version and a hash of its sources) and the sha256 of every output file present
then; the folder counts as complete only while all three still match, so a rerun after a code
change recomputes. Imports only the jax-free :mod:`calm_jax.io.files` (Hydra's plugin scan runs it).
"""

import hashlib
import json
from pathlib import Path

from calm_jax.io.files import METRICS_FILE, RECORDS_FILE, write_atomic

MARKER_FILE = "complete.json"
"""Written in a job's folder after the job COMPLETED: sha256 of its job key and of its files."""
OUTPUT_FILES = (METRICS_FILE, RECORDS_FILE)
"""Job outputs the marker vouches for (those present when the job completed)."""


def sha256(data: bytes | str) -> str:
    """Hex sha256 of bytes (a str as its UTF-8 encoding)."""
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def stored_metrics(out_dir: Path, key: str, record: bool, code: dict) -> dict | None:
    """The metrics a previous run wrote in out_dir for the job with this key, if that run
    completed it with this ``code`` (the marker matches the key and the code identity, lists
    ``metrics.json`` and, when ``record``, ``records.npz``, and every listed file has its
    recorded hash); else None (also for a missing or corrupt marker)."""
    out_dir = Path(out_dir)
    try:
        marker = json.loads((out_dir / MARKER_FILE).read_text())
        if marker.get("job_key_sha256") != sha256(key) or marker.get("code") != code:
            return None
        files = marker["files"]
        if METRICS_FILE not in files or (record and RECORDS_FILE not in files):
            return None
        data = {}
        for name, digest in files.items():
            data[name] = (out_dir / name).read_bytes()
            if sha256(data[name]) != digest:
                return None
        metrics = json.loads(data[METRICS_FILE])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return metrics if isinstance(metrics, dict) else None


def unmark(out_dir: Path) -> None:
    """Before a job (re)runs: drop its marker, so a run interrupted while it replaces the
    files never looks complete, and temporary files a killed writer left behind."""
    out_dir = Path(out_dir)
    (out_dir / MARKER_FILE).unlink(missing_ok=True)
    for name in (*OUTPUT_FILES, MARKER_FILE):
        for tmp in out_dir.glob(f".{name}.*.tmp"):  # calm_jax.io.files.write_atomic's
            tmp.unlink(missing_ok=True)


def mark_complete(out_dir: Path, key: str, job: int, overrides: str, code: dict
                  ) -> Path | None:
    """Write the marker of a job that just COMPLETED (atomically, after its files): sha256 of
    its key, the code identity, sha256 of its output files, its number and overrides; -> the
    marker, or None (no marker) when out_dir holds no ``metrics.json`` (not a calm_jax.cli.app
    task function)."""
    out_dir = Path(out_dir)
    files = {name: sha256((out_dir / name).read_bytes())
             for name in OUTPUT_FILES if (out_dir / name).is_file()}
    if METRICS_FILE not in files:
        return None
    marker = {"job_key_sha256": sha256(key), "code": code, "files": files, "job": job,
              "overrides": overrides}
    return write_atomic(out_dir / MARKER_FILE, (json.dumps(marker, indent=2) + "\n").encode())
