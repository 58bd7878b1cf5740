"""Installable anywhere: the packaging (pyproject's package list, conf/ as the package
``calm_jax.conf``, read by the apps as ``pkg://calm_jax.conf``), the extras and the one-line
stop of a selection whose extra is missing (in process: a present package is made to read as
missing), and the licence and citation files. The wheel itself is built, installed into a fresh
venv and run from outside the checkout by ``.ci/run``."""

import ast
import importlib.util
import sys
import tomllib
from importlib import resources
from pathlib import Path

import pytest
import yaml

from calm_jax.cli import extras
from calm_jax.config import schema

REPO = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
PAPER_TITLE = ("Confidence-Adaptive Lipschitz-Managed Control Barrier Functions for Risk-Aware "
               "Control")


def _hide(monkeypatch, *modules: str) -> None:
    """Make ``modules`` (and their submodules) read as not installed to find_spec."""
    real = importlib.util.find_spec

    def find_spec(name, package=None):
        if any(name == m or name.startswith(m + ".") for m in modules):
            return None
        return real(name, package)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)


# --- packaging ---------------------------------------------------------------------------

def test_every_package_folder_and_config_group_is_listed():
    """pyproject lists its packages (a find cannot map conf/ into calm_jax): every folder of
    calm_jax/ and hydra_plugins/ holding an __init__.py, the hydra_plugins namespace, conf/ as
    calm_jax.conf and each of its config groups; nothing else."""
    found = {".".join(p.parent.relative_to(REPO).parts)
             for top in ("calm_jax", "hydra_plugins") for p in (REPO / top).rglob("__init__.py")}
    found |= {"hydra_plugins", "calm_jax.conf"}
    found |= {f"calm_jax.conf.{d.name}" for d in (REPO / "conf").iterdir()
              if d.is_dir() and any(d.glob("*.yaml"))}
    assert set(SETUPTOOLS["packages"]) == found
    assert not (REPO / "hydra_plugins" / "__init__.py").exists()  # (a namespace package)


def test_conf_is_mapped_into_the_package_with_its_yaml():
    assert SETUPTOOLS["package-dir"] == {"calm_jax.conf": "conf"}
    assert "*.yaml" in SETUPTOOLS["package-data"]["*"]
    # Hydra's pkg:// source reads a package only if it holds an __init__.py (and setuptools'
    # editable finder maps calm_jax.conf to conf/ only then)
    assert (REPO / "conf" / "__init__.py").is_file()
    assert not list((REPO / "calm_jax").glob("conf"))  # conf/ stays at the top level


def test_the_apps_read_the_configs_through_the_package():
    assert schema.CONF_PATH == "pkg://calm_jax.conf"
    for name in ("app", "study"):
        src = (REPO / "calm_jax" / "cli" / f"{name}.py").read_text()
        assert "config_path=schema.CONF_PATH" in src and "config_path=schema.CONF_DIR" not in src
    # CONF_DIR is the folder the installed package reads: the repository's conf/ here (editable)
    spec = importlib.util.find_spec("calm_jax.conf")
    assert spec is not None and Path(schema.CONF_DIR) == Path(
        list(spec.submodule_search_locations)[0]).resolve() == (REPO / "conf").resolve()
    assert resources.files("calm_jax.conf").joinpath("config.yaml").is_file()
    assert resources.files("calm_jax.conf").joinpath("robot", "r2.yaml").is_file()


def test_conf_dir_falls_back_to_the_repository(monkeypatch):
    """The source tree on PYTHONPATH, not installed: calm_jax.conf is not importable."""
    _hide(monkeypatch, "calm_jax.conf")
    assert Path(schema._conf_dir()) == (REPO / "conf").resolve()


def test_hydra_composes_from_the_package_module():
    import copy

    from hydra import compose, initialize_config_module
    from hydra.core.singleton import Singleton

    state = copy.deepcopy(Singleton.get_state())  # (left as found, for Hydra's own suites)
    schema.register_configs()
    try:
        with initialize_config_module(config_module="calm_jax.conf", version_base="1.3"):
            cfg = compose("config", overrides=["robot=r2", "+experiment=e2"])
    finally:
        Singleton.set_state(state)
    assert cfg.robot.name == "r2" and cfg.world.name == "gap" and cfg.experiment == "e2"


# --- extras --------------------------------------------------------------------------------

def test_the_extras_are_declared():
    opt = PYPROJECT["project"]["optional-dependencies"]
    assert set(extras.EXTRAS) | {"cuda", "test"} <= set(opt)
    assert any(r.startswith("hydra-optuna-sweeper") for r in opt["optuna"])
    assert any(r.startswith("submitit") for r in opt["slurm"])
    assert any(r.startswith("cbfpy") for r in opt["compare"])
    assert any(r.startswith("jax[cuda12]") for r in opt["cuda"])
    assert "calm-jax[optuna,slurm,mlflow]" in opt["test"]  # what the tests need
    assert any(r.startswith("mlflow-skinny") for r in opt["mlflow"])
    assert {e for needs in extras.NEEDS.values() for e in needs.values()} <= set(extras.EXTRAS)
    assert "hydra-core>=1.3,<1.4" in PYPROJECT["project"]["dependencies"]


@pytest.mark.parametrize("argv, needs", [
    (["-m", "hydra/sweeper=optuna"], [("hydra/sweeper=optuna", "optuna")]),
    (["-m", "hparams_search=r2_optuna"], [("hparams_search=r2_optuna", "optuna")]),
    (["-m", "+hparams_search=r2_optuna", "seeds=2"], [("hparams_search=r2_optuna", "optuna")]),
    (["-m", "hydra/launcher=batched_submitit_local", "seed=0,1"],
     [("hydra/launcher=batched_submitit_local", "slurm")]),
    (["hydra/launcher=batched_submitit_slurm", "hydra/sweeper=optuna"],
     [("hydra/sweeper=optuna", "optuna"), ("hydra/launcher=batched_submitit_slurm", "slurm")]),
    (["-m", "hparams_search=r2_optuna", "hydra/sweeper=basic"], []),  # the command line wins
    (["-m", "+experiment=e2"], []),  # (the calm sweeper: no extra)
    (["-m", "robot=r0,r1,r2", "seed=0,1", "hydra/launcher=batched"], []),
    (["--cfg", "job", "sim.horizon=1", "hparams_search=nonexistent", "~seeds"], []),
    ([], []),
])
def test_which_selection_needs_which_extra(argv, needs):
    assert extras.hydra_needs(argv) == needs


def test_a_preset_is_read_from_its_defaults(tmp_path):
    (tmp_path / "hparams_search").mkdir()
    (tmp_path / "hparams_search" / "grid.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /hydra/launcher: batched_submitit_slurm\n")
    assert extras.hydra_needs(["hparams_search=grid"], conf=tmp_path) == [
        ("hparams_search=grid", "slurm")]


@pytest.mark.parametrize("argv, hidden, line", [
    (["-m", "hydra/sweeper=optuna"], "optuna",
     "calm-jax: hydra/sweeper=optuna needs the optuna extra: pip install 'calm-jax[optuna]'"),
    (["-m", "hparams_search=r2_optuna"], "hydra_plugins.hydra_optuna_sweeper",
     "calm-jax: hparams_search=r2_optuna needs the optuna extra: pip install 'calm-jax[optuna]'"),
    (["-m", "hydra/launcher=batched_submitit_local"], "submitit",
     "calm-jax: hydra/launcher=batched_submitit_local needs the slurm extra: "
     "pip install 'calm-jax[slurm]'"),
])
def test_calm_jax_stops_with_one_line_before_hydra_starts(monkeypatch, capsys, argv, hidden,
                                                            line):
    from calm_jax.cli import app

    _hide(monkeypatch, hidden)
    monkeypatch.setattr(sys, "argv", ["calm-jax", *argv])
    monkeypatch.setattr(app, "_app", lambda: pytest.fail("Hydra started"))
    monkeypatch.setattr(schema, "register_configs", lambda: pytest.fail("Hydra started"))
    with pytest.raises(SystemExit) as e:
        app.main()
    out = capsys.readouterr()
    assert e.value.code == 2 and out.err == line + "\n" and out.out == ""


def test_an_installed_extra_lets_the_selection_through(monkeypatch):
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, package=None: object())
    assert all(extras.missing(extra) == [] for extra in extras.EXTRAS)  # (all found)
    extras.check_hydra("calm-jax", ["-m", "hparams_search=r2_optuna",
                                    "hydra/launcher=batched_submitit_slurm"])


def test_calm_jax_study_stops_with_one_line(monkeypatch, capsys):
    from calm_jax.cli import study

    _hide(monkeypatch, "submitit")
    monkeypatch.setattr(sys, "argv", ["calm-jax-study"])
    monkeypatch.setattr(schema, "register_configs", lambda: pytest.fail("Hydra started"))
    with pytest.raises(SystemExit) as e:
        study.main(["hydra/launcher=batched_submitit_slurm", "study.n=2"])
    assert e.value.code == 2 and capsys.readouterr().err == (
        "calm-jax-study: hydra/launcher=batched_submitit_slurm needs the slurm extra: "
        "pip install 'calm-jax[slurm]'\n")


def test_calm_jax_bench_compare_stops_with_one_line(monkeypatch, capsys):
    from calm_jax.cli import bench

    _hide(monkeypatch, "cbfpy")
    monkeypatch.setattr(bench, "run", lambda a: pytest.fail("the bench started"))
    with pytest.raises(SystemExit) as e:
        bench.main(["--compare", "--batches", "1"])
    assert e.value.code == 2 and capsys.readouterr().err == (
        "calm-jax-bench: --compare needs the compare extra: pip install 'calm-jax[compare]'\n")


def test_the_submitit_launcher_names_the_extra_when_chosen_in_a_file(monkeypatch):
    """Chosen in a config file, not on the command line: the launcher's own import says it."""
    from hydra_plugins.calm_batched_launcher.submitit_chunks import ChunkedSubmititLauncher

    monkeypatch.setitem(sys.modules, "submitit", None)  # (import submitit raises ImportError)
    with pytest.raises(ImportError, match=r"hydra/launcher=batched_submitit_local needs the "
                                          r"slurm extra: pip install 'calm-jax\[slurm\]'"):
        ChunkedSubmititLauncher(executor="local")._precompute(None, [])


def test_the_extras_helper_imports_no_jax():
    tree = ast.parse((REPO / "calm_jax" / "cli" / "extras.py").read_text())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert mods <= {"__future__", "importlib.util", "sys", "collections.abc", "pathlib",
                    "yaml", "calm_jax.config.schema"}, mods


# --- licence and citation -----------------------------------------------------------------

def test_licence_and_citation():
    text = (REPO / "LICENSE").read_text()
    assert text.lstrip().startswith("Apache License") and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text and "Copyright 2026 the calm_jax authors" in text
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    assert PYPROJECT["project"]["license-files"] == ["LICENSE"]
    cff = yaml.safe_load((REPO / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["license"] == "Apache-2.0"
    assert cff["type"] == "software" and "calm_jax" in cff["title"] and cff["authors"]
    assert cff["version"] == PYPROJECT["project"]["version"]
    paper = cff["preferred-citation"]
    assert paper["title"] == PAPER_TITLE and paper["type"] == "article" and paper["authors"]
    assert "doi" not in paper  # (none is known)
    spec = REPO.parent / "shared" / "spec" / "calm-cbf-paper.md"
    if spec.is_file():
        assert f"# {PAPER_TITLE}" in spec.read_text()
