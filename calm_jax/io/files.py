"""Results on disk, written atomically: a temporary file in the same folder, then a rename, so a
reader (or a rerun after Ctrl-C) sees either the whole file or none of it."""

from __future__ import annotations

import io
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

METRICS_FILE = "metrics.json"
RECORDS_FILE = "records.npz"
RUNS_FILE, SUMMARY_FILE = "runs.csv", "summary.json"
"""A seed study's per-run table and summary (:mod:`calm_jax.run.study`)."""


def check_output_dir(path: str | os.PathLike, prog: str) -> Path:
    """Create the output folder ``path`` and prove it writable (a temporary file) before any
    work starts; on failure print one line naming ``prog`` and the path and exit with code 2."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        print(f"{prog}: cannot write to the output folder {str(path)!r}: "
              f"{e.strerror or e}", file=sys.stderr)
        raise SystemExit(2) from None
    return path


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write bytes to path via a temporary sibling and os.replace; -> the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path, obj) -> Path:
    """Atomic JSON (NaN/Inf written as null)."""
    def clean(o):
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, np.generic):
            return clean(o.item())
        return o

    return write_atomic(path, (json.dumps(clean(obj), indent=2) + "\n").encode())


def write_npz(path, arrays: dict) -> Path:
    """Atomic compressed .npz of numpy arrays."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return write_atomic(path, buf.getvalue())
