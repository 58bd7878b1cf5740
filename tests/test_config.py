"""Config validation: clear errors naming field and value, before any compilation."""

import dataclasses
import subprocess
import sys

import pytest

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.run import engine


@pytest.mark.parametrize("changes, field", [
    ({"world.obstacle_radius": -1.0}, "world.obstacle_radius"),
    ({"perception.sigma_min": 0.5}, "perception.sigma_min"),
    ({"robot.name": "r9"}, "robot.name"),
    ({"world.name": "moon"}, "world.name"),
    ({"supervisor.betas": [100.0, 50.0, 60.0, 80.0]}, "supervisor.betas"),
    ({"supervisor.betas": [0.0, 50.0, 60.0, 80.0]}, "supervisor.betas"),
    ({"supervisor.v_maxs": [1.0, 0.5, 0.6, 0.7]}, "supervisor.v_maxs"),
    ({"supervisor.h_rel": 0.1}, "supervisor.h_rel"),
    ({"supervisor.eta_rel": 0.06}, "supervisor.eta_rel"),
    ({"supervisor.T": 0}, "supervisor.T"),
    ({"supervisor.T": 500}, "supervisor.T"),
    ({"supervisor.T_hold": 0}, "supervisor.T_hold"),
    ({"sim.dt": 0.0}, "sim.dt"),
    ({"robot.gamma": -1.0}, "robot.gamma"),
    ({"robot.gamma": 5.0, "sim.dt": 0.5}, "robot.gamma"),  # gamma dt = 2.5: voids the step
    ({"robot.gamma": 50.0}, "robot.gamma"),  # gamma dt = 1 at the default dt = 0.02
    ({"seeds": 0}, "seeds"),
    ({"world.start": [4.0, 2.5]}, "world.start"),  # inside the first opening's upper circle
    ({"world.goal": [40.0, 0.0]}, "world.goal"),  # outside the workspace
])
def test_bad_values_name_the_field_and_value(changes, field):
    cfg = schema.replace(schema.Config(), **changes)
    with pytest.raises(schema.ConfigError) as e:
        validate(cfg)
    assert any(p.startswith(field) for p in e.value.problems), e.value.problems


def test_every_field_declares_its_rule_beside_it():
    """A job field's check is declared with the field (schema.checked): a field added
    without one fails here; a "cross" field names the fields it is checked with."""
    from calm_jax.config.validate import CHECKS, RULES

    for sec in ("world", "robot", "dynamics", "perception", "supervisor", "sim"):
        for f in dataclasses.fields(getattr(schema.Config(), sec)):
            assert f"{sec}.{f.name}" in RULES, f"{sec}.{f.name}"
    assert {"seed", "seeds"} <= set(RULES) and not any(p.startswith("study") for p in RULES)
    for r in RULES.values():
        if r.check == "cross":
            assert r.args and all(a in RULES for a in r.args), r
        else:
            assert r.check in CHECKS and r.why and "{" not in r.why, r


def test_the_schema_imports_no_jax():
    code = ("import sys, calm_jax.config.schema; "
            "assert not [m for m in sys.modules if m.split('.')[0] in ('jax', 'numpy') "
            "or m in ('calm_jax.worlds.world', 'calm_jax.worlds.builders', "
            "'calm_jax.config.validate')], sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_start_inside_an_obstacle_is_reported_with_its_geometry():
    from calm_jax.worlds.builders import make_world
    from calm_jax.worlds.world import geometry_problems

    w = make_world([(0.0, 0.0)], [1.0], [(1.0, 1.0)], (-5, -5), (5, 5), (0.5, 0.0), (4, 4),
                   [(0.5, 0.0), (4, 4)])
    probs = geometry_problems(w)
    assert len(probs) == 1 and probs[0].startswith("world.start")
    assert "inside obstacle 0" in probs[0]


def test_invalid_job_does_not_stop_the_others():
    cfgs = [schema.replace(schema.Config(), **{"sim.horizon": 0.1}),
            schema.replace(schema.Config(), **{"sim.horizon": 0.1, "perception.sigma_min": 0.5})]
    ok, bad = engine.run_configs(cfgs)
    assert ok.error is None and ok.metrics["world"] == "gap"
    assert isinstance(bad.error, schema.ConfigError) and bad.metrics is None


@pytest.mark.parametrize("arg, field", [
    ("perception.sigma_min=0.5", "perception.sigma_min = 0.5"),
    ("robot.name=r9", "robot.name = 'r9'"),
])
def test_cli_exits_nonzero_with_a_one_line_error(run_app, capsys, tmp_path, arg, field):
    """The CLI stops before compiling anything: exit code 2 and one line per problem (the app
    run in-process; tests/test_fuzz_config.py starts the console script itself)."""
    assert run_app(arg, f"hydra.run.dir={tmp_path}") == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("calm-jax: config error:")]
    assert len(lines) == 1 and field in lines[0], err
    assert not (tmp_path / "metrics.json").exists()


def test_gamma_dt_error_names_both_fields():
    with pytest.raises(schema.ConfigError) as e:
        validate(schema.replace(schema.Config(), **{"robot.gamma": 20.0, "sim.dt": 0.1}))
    (msg,) = [p for p in e.value.problems if p.startswith("robot.gamma")]
    assert "sim.dt" in msg and "< 1" in msg
    validate(schema.replace(schema.Config(), **{"robot.gamma": 49.0}))  # gamma dt = 0.98 is valid


@pytest.mark.parametrize("argv", [["--out", "/proc/nope"], ["--out", "/dev/null/x"]])
def test_unwritable_output_folder_is_one_line_and_exit_2(argv, capsys):
    from calm_jax.cli import reproduce

    with pytest.raises(SystemExit) as e:
        reproduce.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("calm-jax-reproduce: cannot write")
    assert argv[1] in err[0]


def test_bench_json_path_is_checked_before_any_work(capsys):
    from calm_jax.cli import bench

    with pytest.raises(SystemExit) as e:
        bench.main(["--json", "/proc/nope/bench.json", "--batches", "1"])
    assert e.value.code == 2 and "calm-jax-bench: cannot write" in capsys.readouterr().err


def test_robot_parameter_defaults_agree_in_dataclass_schema_and_conf():
    """Each robot parameter's default is written three times: the dynamics dataclass (the
    library's), DynamicsConf (the schema's; None = the robot's own) and conf/dynamics/<robot>.yaml
    (what Hydra users read). They must agree. (Cost: milliseconds, no compile.)"""
    from omegaconf import OmegaConf

    from calm_jax.dynamics import DYNAMICS, parameters

    schema_defaults = {f.name: f.default for f in dataclasses.fields(schema.DynamicsConf)}
    for name, cls in DYNAMICS.items():
        conf = OmegaConf.load(f"{schema.CONF_DIR}/dynamics/{name}.yaml")
        conf = conf.get("dynamics", conf)  # a file under `# @package _global_` nests its keys
        library = {f.name: f.default for f in dataclasses.fields(cls)}
        for p in parameters(name):
            assert conf.get(p) == library[p], (name, p, conf.get(p), library[p])
            assert schema_defaults[p] in (None, library[p]), (name, p, schema_defaults[p])
