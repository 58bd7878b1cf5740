"""The identity of the code that produced a result (jax-free): the package version and a hash
of the ``calm_jax`` sources as imported, so a resumed sweep recomputes after a code change."""

from __future__ import annotations

import functools
import hashlib
from importlib import metadata
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]


def source_hash(package_dir: Path = PACKAGE_DIR) -> str:
    """sha256 over every ``*.py`` file of the package (relative path and bytes, in sorted
    order): any edit of a source file changes it; -> hex digest."""
    h = hashlib.sha256()
    for path in sorted(package_dir.rglob("*.py")):
        h.update(path.relative_to(package_dir).as_posix().encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def version() -> str:
    """The installed distribution's version (``unknown`` when run from an uninstalled copy)."""
    try:
        return metadata.version("calm-jax")
    except metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def code_identity() -> dict[str, str]:
    """{"version", "sources_sha256"} of the calm_jax this process imported (computed once)."""
    return {"version": version(), "sources_sha256": source_hash()}
