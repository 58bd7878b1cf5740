"""Hostile input: fuzzed configs and worlds give a clear error naming the field, never a crash;
a run poisoned inside the jitted rollout is flagged and leaves its batch alone.

Cost (2 cores, otherwise idle): about 24 s: the poisoned batch's rollout compile ~11 s (a module
fixture), the console script ~2 s, the property tests ~8 s (validate and numpy only: their
drawn shapes compile nothing but a few tiny array conversions, ~0.3 s in all).

``validate`` must return or raise ConfigError whose every problem reads "field = value: why"
(field a dotted config field, value that field's value); ``make_world`` must raise ValueError
naming the argument ("world.<name>..."); the CLI exits 2 with one line per problem.
"""

import dataclasses
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from calm_jax.config import schema
from calm_jax.config.validate import validate
from calm_jax.core.sharding import stack_params
from calm_jax.model.status import NONFINITE as STATUS_NONFINITE
from calm_jax.run import engine
from calm_jax.run.report import run_metrics
from calm_jax.sim.rollout import batch_rollout
from calm_jax.worlds.builders import make_world
from calm_jax.worlds.world import geometry_problems

SECTIONS = ("world", "robot", "perception", "supervisor", "sim")
FIELDS = {f"{sec}.{f.name}": str(f.type) for sec in SECTIONS
          for f in dataclasses.fields(getattr(schema.Config(), sec))}
FIELDS |= {"seed": "int", "seeds": "int"}
DERIVED = {"world.radii", "world.beacons"}  # geometry problems name the built world's fields
VALUE_FROM_WORLD = {"world.start", "world.goal"}  # printed from the built (float32) world
PROBLEM = re.compile(r"^([A-Za-z_]+(?:\.[A-Za-z_]+)?) = ")

NAN, INF = math.nan, math.inf
FLOAT_EXTREMES = [1e308, -1e308, 5e-324, -5e-324, 1e-300, 0.0, -0.0, -1.0, NAN, INF, -INF,
                  1e30, 3.5e38, 1e-12]
INT_EXTREMES = [0, -1, -(2**31), 2**31, 2**63, 10**30, 10**400]
LIST_EXTREMES = [[], [NAN], [NAN] * 4, [INF] * 4, [1e308] * 4, [5e-324] * 4, [-1.0] * 4,
                 [1.0] * 17, [100.0] * 16, [50.0, 60.0], [1.0, "x", 2.0, 3.0], [None] * 4,
                 [[1.0]] * 4, [True] * 4]
NAME_EXTREMES = ["", " ", "GAP", "gap ", "gap\x00", "r0\n", "é" * 3, "x" * 1000, "None",
                 "../../etc", "${oc.env:HOME}", "%s%n", "\ud800"]
ODD = [None, "1.0", "nan", b"1", [1.0], {"a": 1}, True, object()]

floats = st.one_of(st.sampled_from(FLOAT_EXTREMES), st.floats(), st.floats(-10, 10))
ints = st.one_of(st.sampled_from(INT_EXTREMES), st.integers(-(2**70), 2**70),
                 st.integers(-3, 300))
lists = st.one_of(st.sampled_from(LIST_EXTREMES),
                  st.lists(st.one_of(floats, ints), max_size=20),
                  st.lists(st.floats(0.1, 100), min_size=1, max_size=5).map(sorted))
names = st.one_of(st.sampled_from(NAME_EXTREMES), st.text(max_size=40),
                  st.sampled_from(["gap", "cluttered", "random", "r0", "r1", "r2"]))
odd = st.sampled_from(ODD)


def value_strategy(field: str):
    kind = FIELDS[field]
    if kind == "str":
        return st.one_of(names, odd)
    if kind == "bool":
        return st.one_of(st.booleans(), odd, floats)
    if kind.startswith("list"):
        if field in ("world.start", "world.goal"):
            return st.one_of(st.none(), st.lists(floats, max_size=3), odd)
        return st.one_of(lists, odd, floats)
    if kind == "int":
        return st.one_of(ints, floats, odd)
    return st.one_of(floats, ints, odd)


def _get(cfg, field):
    obj = cfg
    for part in field.split("."):
        obj = getattr(obj, part)
    return obj


def _certainly_invalid(field, value) -> bool:
    """NaN anywhere, or a non-number where a number belongs: its own field must be named."""
    vals = value if isinstance(value, list) else [value]
    if any(isinstance(v, float) and math.isnan(v) for v in vals):
        return True
    if FIELDS[field] in ("float", "int"):
        return isinstance(value, bool) or not isinstance(value, (int, float))
    return False


def check_validate(changes: dict) -> str:
    """validate(defaults with changes) returns or raises a clean ConfigError; -> outcome."""
    cfg = schema.replace(schema.Config(), **changes)
    try:
        validate(cfg)
    except schema.ConfigError as e:
        assert e.problems, "a ConfigError without problems"
        for q in e.problems:
            assert isinstance(q, str)
            m = PROBLEM.match(q)
            assert m, f"problem does not start with a dotted field: {q!r}"
            field = m.group(1)
            assert field in FIELDS or field in DERIVED, q
            if field in FIELDS and field not in VALUE_FROM_WORLD:
                assert q.startswith(f"{field} = {_get(cfg, field)!r}: "), q
        if len(changes) == 1:
            [(field, value)] = changes.items()
            if _certainly_invalid(field, value):
                assert any(q.startswith(f"{field} = ") for q in e.problems), (field, e.problems)
        return "error"
    return "ok"


FUZZ = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("field", sorted(FIELDS))
def test_every_field_with_extreme_values(field):
    kind = FIELDS[field]
    values = (NAME_EXTREMES if kind == "str" else LIST_EXTREMES if kind.startswith("list")
              else FLOAT_EXTREMES + INT_EXTREMES) + ODD
    outcomes = [check_validate({field: v}) for v in values]
    if kind != "bool":
        assert "error" in outcomes


@FUZZ
@given(data=st.data(), field=st.sampled_from(sorted(FIELDS)))
def test_fuzz_one_field(data, field):
    event(check_validate({field: data.draw(value_strategy(field), label=field)}))


@FUZZ
@given(data=st.data(),
       fields=st.lists(st.sampled_from(sorted(FIELDS)), min_size=2, max_size=6, unique=True))
def test_fuzz_many_fields(data, fields):
    event(check_validate({f: data.draw(value_strategy(f), label=f) for f in fields}))


def log_uniform(lo, hi):
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: min(max(10.0**e, lo), hi))


@settings(max_examples=300, deadline=None)
@given(st.fixed_dictionaries({
    "robot.gamma": log_uniform(1e-9, 1e6), "robot.eps_scale": log_uniform(1e-9, 1e3),
    "perception.sigma_max": log_uniform(0.02, 10), "world.cell": log_uniform(1e-3, 1e3),
    "world.spacing": log_uniform(1e-3, 1e3), "world.obstacle_radius": log_uniform(1e-3, 100),
    "sim.dt": log_uniform(1e-7, 1), "sim.horizon": log_uniform(1e-7, 1e6)}))
def test_fuzz_in_range_values(changes):
    """Values inside every per-field range still meet the derived limits (steps, tables,
    window, geometry) with a clean error or pass; a pass is a runnable static signature."""
    outcome = check_validate(changes)
    event(outcome)
    if outcome == "ok":
        cfg = schema.replace(schema.Config(), **changes)
        assert round(cfg.sim.horizon / cfg.sim.dt) <= 10**6


@pytest.mark.parametrize("changes, field", [
    ({"world.cell": 20.0}, "world.cell"),  # the window (2 cells) overran a 1-cell-tall grid
    ({"perception.sigma_max": 5.0}, "world.cell"),  # window 62 x 62 > the 64 x 20 grid
    ({"world.cell": 1e-3}, "world.cell"),  # 4.6e10 table values
    ({"sim.dt": 1e-300}, "sim.horizon"),  # 6e301 steps
    ({"sim.horizon": NAN}, "sim.horizon"),
    ({"seeds": 10**8}, "seeds"),
    ({"supervisor.T_hold": 2**40}, "supervisor.T_hold"),  # overflowed int32 after validation
    ({"world.spacing": 1e-6}, "world.goal"),  # start = goal
    ({"world.obstacle_radius": 1e308}, "world.obstacle_radius"),
    ({"world.start": [NAN, 0.0]}, "world.start"),
    ({"world.start": [4.0, 2.2]}, "world.start"),  # overlaps an obstacle's barrier
    ({"world.obstacle_radius": 3.0, "world.spacing": 1.0, "world.start": [1.0, 3.0]},
     "world.start"),  # inside a pile of overlapping disks
])
def test_hostile_values_found_by_fuzzing(changes, field):
    with pytest.raises(schema.ConfigError) as e:
        validate(schema.replace(schema.Config(), **changes))
    assert any(q.startswith(f"{field} = ") for q in e.value.problems), e.value.problems


# -- geometry and user-supplied worlds --------------------------------------------------------

WORLD_ARGS = dict(centers=[(3.0, 0.0), (6.0, 1.0)], radii=[1.0, 0.5], beacons=[(1.0, 1.0)],
                  lo=(-5.0, -5.0), hi=(10.0, 5.0), start=(0.0, 0.0), goal=(9.0, 0.0),
                  route=[(0.0, 0.0), (9.0, 0.0)])
SHAPES = {"centers": "n2", "radii": "n", "beacons": "n2", "route": "n2", "lo": "2", "hi": "2",
          "start": "2", "goal": "2"}
CROSS = ("world.radii: ", "world.hi = ", "world.route: needs at least 2")

bad_arrays = st.one_of(
    st.lists(st.lists(floats, max_size=4), max_size=4),  # ragged, wrong widths, NaN
    st.lists(floats, max_size=6),
    floats, odd, st.sampled_from(["abc", "", [[1.0, 2.0], [3.0]], [[[1.0, 2.0]]], 10**400]),
)


@settings(max_examples=1000, deadline=None)
@given(field=st.sampled_from(sorted(SHAPES)), value=bad_arrays)
def test_fuzz_make_world(field, value):
    args = dict(WORLD_ARGS, **{field: value})
    try:
        w = make_world(**args)
    except ValueError as e:
        msg = str(e)
        assert msg.startswith(f"world.{field}") or msg.startswith(CROSS), (field, msg)
        event("ValueError")
        return
    event("accepted")
    for name in SHAPES:  # accepted: right shapes, all finite
        a = np.asarray(getattr(w, name))
        assert np.all(np.isfinite(a)), name
    assert w.centers.shape[-1] == 2 and w.route.shape[0] >= 2


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-2, 2)), max_size=6),
       st.integers(0, 3))
def test_coincident_and_overlapping_obstacles(obstacles, n_copies):
    """Duplicated circles, circles over the start or goal, zero or negative radii: geometry
    problems are reported as data ("world.start = ...: inside obstacle k"), never a crash."""
    obstacles = obstacles + obstacles[:1] * n_copies  # coincident copies
    centers = [(x, y) for x, y, _ in obstacles]
    radii = [r for _, _, r in obstacles]
    w = make_world(centers, radii, [(1.0, 1.0)], (-5, -5), (5, 5), (0.0, 0.0), (4.0, 4.0),
                   [(0.0, 0.0), (4.0, 4.0)])
    probs = geometry_problems(w)
    for q in probs:
        assert q.startswith(("world.start = ", "world.goal = ", "world.radii = ")), q
    h = [math.dist((0.0, 0.0), c) - r - 0.707 for c, r in zip(centers, radii, strict=True)]
    if any(r <= 0 for r in radii):
        assert any(q.startswith("world.radii") for q in probs)
    elif any(v < -1e-3 for v in h):
        assert any(q.startswith("world.start") and "inside obstacle" in q for q in probs)


# -- the CLI ------------------------------------------------------------------------------------

CLI = shutil.which("calm-jax") or str(Path(sys.executable).parent / "calm-jax")


def _one_error_line(err: str, needle: str) -> None:
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("calm-jax: config error: ")]
    assert len(lines) == 1 and needle in lines[0], err


@pytest.mark.subprocess
def test_console_script_bad_value_exits_2_with_one_line(tmp_path):
    """The installed ``calm-jax`` itself: exit 2, one line, no traceback, nothing written."""
    p = subprocess.run([CLI, "sim.horizon=nan", "seed=0", f"hydra.run.dir={tmp_path}"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    _one_error_line(p.stderr + p.stdout, "sim.horizon = nan")
    assert not (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("arg, needle", [
    ("perception.sigma_max=inf", "perception.sigma_max = inf"),
    ("world.cell=20", "world.cell = 20.0"),
    ("seeds=100000000", "seeds = 100000000"),
])
def test_cli_bad_values_exit_2_with_one_line(run_app, capsys, tmp_path, arg, needle):
    """The same through the app in-process (what a subprocess would add is covered above)."""
    assert run_app(arg, "sim.horizon=1.0", f"hydra.run.dir={tmp_path}") == 2
    out = capsys.readouterr()
    _one_error_line(out.err + out.out, needle)
    assert not (tmp_path / "metrics.json").exists()


# -- failure as data ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch():
    """Eight runs of one job (seeds 0-7, 10 steps: the shape of every 8-run gap-world batch,
    a shared program), their rollout and unpoisoned metrics."""
    g = engine.Engine().build_group(engine.validated_jobs([schema.replace(
        schema.Config(), **{"sim.horizon": 0.2, "seeds": 8})]))
    params = stack_params(g.params)
    fn = batch_rollout(g.static)
    m, _ = fn(g.worlds, g.tables, params)
    return g, params, fn, jax.device_get(m)


def _poison(params, leaf, value, run=1):
    def f(path, x):
        return x.at[run].set(value) if jax.tree_util.keystr(path) == leaf else x
    return jax.tree_util.tree_map_with_path(f, params)


POISONS = [(".gamma", NAN), (".gamma", INF), (".eps_scale", NAN), (".gain", INF),
           (".perception.sigma_max", NAN), (".supervisor.h_up", NAN)]


@pytest.mark.parametrize("leaf, value", POISONS)
def test_poisoned_run_leaves_its_batch_bit_identical(batch, leaf, value):
    g, params, fn, m0 = batch
    m, _ = fn(g.worlds, g.tables, _poison(params, leaf, value))
    m = jax.device_get(m)
    for k in m0:
        a, b = np.asarray(m[k]), np.asarray(m0[k])
        assert np.array_equal(np.delete(a, 1, 0), np.delete(b, 1, 0), equal_nan=True), k


@pytest.mark.parametrize("leaf, value", POISONS)
def test_poisoned_run_is_flagged_nonfinite(batch, leaf, value):
    g, params, fn, _ = batch
    m, _ = fn(g.worlds, g.tables, _poison(params, leaf, value))
    m = jax.device_get(m)
    status = np.asarray(m["status"])
    assert status[1] & STATUS_NONFINITE
    assert "nonfinite" in run_metrics(m, 1)["status"]
    assert not np.any(np.delete(status, 1) & STATUS_NONFINITE)
