"""Optional extras (pyproject.toml's ``[project.optional-dependencies]``): which selection
needs which, checked by the command lines before Hydra starts, so that a selection whose extra
is missing stops with one line naming the pip command (exit code 2) instead of a Hydra error
or a traceback deep in a sweep.

    calm-jax: hydra/sweeper=optuna needs the optuna extra: pip install 'calm-jax[optuna]'

Jax-free: it only looks modules up (:func:`importlib.util.find_spec`, nothing is imported) and
reads the presets' YAML.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

EXTRAS: dict[str, tuple[str, ...]] = {
    "optuna": ("hydra_plugins.hydra_optuna_sweeper", "optuna"),
    "slurm": ("submitit",),
    "compare": ("cbfpy",),
    "mlflow": ("mlflow", "sqlalchemy", "alembic"),
}
"""Extra -> the modules it installs that its selections import (``compare``: cbfpy; its
elastiqp backend is optional there, a missing one is reported as a failed backend)."""

NEEDS: dict[str, dict[str, str]] = {
    "hydra/sweeper": {"optuna": "optuna"},
    "hydra/launcher": {"batched_submitit_local": "slurm", "batched_submitit_slurm": "slurm"},
    "hydra/callbacks": {"mlflow": "mlflow"},
}
"""Hydra group -> {option: the extra it needs}."""


def installed(module: str) -> bool:
    """Whether ``module`` can be imported (looked up, not imported)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent that is missing, or a broken entry
        return False


def missing(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported ([] when it is installed)."""
    return [m for m in EXTRAS[extra] if not installed(m)]


def hint(selection: str, extra: str) -> str:
    """'<selection> needs the <extra> extra: pip install 'calm-jax[<extra>]''."""
    return f"{selection} needs the {extra} extra: pip install 'calm-jax[{extra}]'"


def require(prog: str, selection: str, extra: str) -> None:
    """Exit 2 with one line on stderr if ``extra`` (needed by ``selection``) is missing."""
    if missing(extra):
        print(f"{prog}: {hint(selection, extra)}", file=sys.stderr)
        sys.exit(2)


def _conf_dir() -> Path:
    from calm_jax.config.schema import CONF_DIR

    return Path(CONF_DIR)


def _overrides(argv: Iterable[str]) -> list[tuple[str, list[str]]]:
    """(key, [values]) of each ``key=value`` override of a Hydra command line (``+``/``++``
    prefixes dropped; a sweep ``a,b`` gives both values; flags and deletions skipped)."""
    out = []
    for arg in argv:
        if arg.startswith(("-", "~")) or "=" not in arg:
            continue
        key, value = arg.split("=", 1)
        values = [v.strip().strip("'\"") for v in value.strip("[]() ").split(",")]
        out.append((key.lstrip("+"), [v for v in values if v]))
    return out


def _preset_overrides(group: str, option: str, conf: Path) -> dict[str, str]:
    """{hydra group: option} that ``conf/<group>/<option>.yaml`` overrides in its defaults
    list (``- override /hydra/sweeper: optuna``), for the groups of :data:`NEEDS`."""
    path = conf / group / f"{option}.yaml"
    if "/" in option or not path.is_file():
        return {}
    import yaml  # (Hydra's own dependency, through omegaconf)

    try:
        defaults = (yaml.safe_load(path.read_text()) or {}).get("defaults") or []
    except (yaml.YAMLError, AttributeError, OSError):
        return {}  # (Hydra reports a broken file itself)
    out = {}
    for entry in defaults:
        if not isinstance(entry, dict):
            continue
        for k, v in entry.items():
            name = str(k).removeprefix("override").strip().lstrip("/")
            if name in NEEDS and isinstance(v, str):
                out[name] = v
    return out


def hydra_needs(argv: Sequence[str], conf: Path | None = None) -> list[tuple[str, str]]:
    """(selection, extra) of each extra a Hydra command line needs: a ``hydra/sweeper=`` or
    ``hydra/launcher=`` option of :data:`NEEDS`, or a preset (``hparams_search=r2_optuna``,
    any ``group=option`` of ``conf/``) whose defaults override one; the command line's own
    ``hydra/...=`` wins over a preset's, as in Hydra."""
    conf = _conf_dir() if conf is None else conf
    explicit: dict[str, list[tuple[str, str]]] = {}  # hydra group -> [(selection, option)]
    presets: dict[str, list[tuple[str, str]]] = {}
    for key, values in _overrides(argv):
        group = key.split("@", 1)[0]
        for value in values:
            if group in NEEDS:
                explicit.setdefault(group, []).append((f"{key}={value}", value))
            elif not group.startswith("hydra") and "." not in group:
                for g, option in _preset_overrides(group, value, conf).items():
                    presets.setdefault(g, []).append((f"{key}={value}", option))
    return [(sel, NEEDS[g][opt]) for g in NEEDS
            for sel, opt in explicit.get(g) or presets.get(g, []) if opt in NEEDS[g]]


def check_hydra(prog: str, argv: Sequence[str]) -> None:
    """Exit 2 with one line naming the pip command if the Hydra command line ``argv`` selects
    something whose extra is missing (the first such selection)."""
    for selection, extra in hydra_needs(argv):
        require(prog, selection, extra)
