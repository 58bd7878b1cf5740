"""Eager validation of a config, before anything is compiled: every bad field gets one
"field = value: reason" line of a :class:`calm_jax.config.schema.ConfigError`.

Three stages, each reporting every problem it finds: (1) each field's own rule, declared beside
the field in :mod:`.schema` (:func:`.schema.checked`) and applied here by walking
the schema; (2) the checks between fields (:func:`cross_problems`); (3) the world's geometry and
the sizes it implies (:func:`world_problems`). A stage runs only when the one before found
nothing. ``cfg.study`` is not checked here (:mod:`calm_jax.run.study` has its own check).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import itertools
import math
from collections.abc import Mapping

import numpy as np

from calm_jax.config.lower import half_width
from calm_jax.config.schema import TINY, Config, ConfigError, Ref, level_speeds
from calm_jax.dynamics import DYNAMICS, make_dynamics, parameters
from calm_jax.model.lipschitz import grid_shape, window_size
from calm_jax.worlds.builders import build_world
from calm_jax.worlds.world import World, geometry_problems

# -- predicates: false where they raise (huge ints, odd types), so a hostile value is a problem,
#    never a traceback


def _safe(pred):
    """pred, made false where it raises."""
    @functools.wraps(pred)
    def f(*args, **kw):
        try:
            return bool(pred(*args, **kw))
        except Exception:
            return False
    return f


@_safe
def _real(v):
    """A real number: not a bool, str, list, None."""
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, (bool, np.bool_)))


@_safe
def _num(v, lo, hi, *, lo_open=True, finite=True):
    """Real, not NaN, in (lo, hi] (lo_open) or [lo, hi]; finite unless not finite."""
    return (_real(v) and not math.isnan(v) and (math.isfinite(v) or not finite)
            and (lo < v if lo_open else lo <= v) and v <= hi)


@_safe
def _integer(v, lo, hi):
    """An int (or an integral float) in [lo, hi]."""
    return _real(v) and lo <= v <= hi and float(v).is_integer()


@_safe
def _numbers(v):
    """A list of real numbers."""
    return (isinstance(v, (list, tuple, np.ndarray)) and not isinstance(v, str)
            and all(_real(x) for x in v))


@_safe
def _point(v):
    """None, or [x, y] finite, |x|, |y| <= 1e6."""
    return v is None or (_numbers(v) and len(v) == 2 and all(abs(x) <= 1e6 for x in v))


CHECKS = {  # the rules of calm_jax.config.schema.checked: name -> predicate(value, *bounds)
    "closed": _safe(lambda v, lo, hi: _num(v, lo, hi, lo_open=False)),
    "above": _safe(lambda v, lo, hi: _num(v, lo, hi)),
    "at_least": _safe(lambda v, lo: _num(v, lo, math.inf, lo_open=False, finite=False)),
    "integer": _integer,
    "bool": _safe(lambda v: isinstance(v, (bool, np.bool_))),
    "numbers": _numbers,
    "point": _point,
    "one_of": _safe(lambda v, names: isinstance(v, str) and v in names),
    "names_of": _safe(lambda v, names: isinstance(v, (list, tuple)) and not isinstance(v, str)
                      and all(isinstance(x, str) and x in names for x in v)),
}


# -- stage 1: each field's own rule -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FieldRule:
    """One field's rule, its bounds resolved: ``path`` must pass ``check(value, *args)``."""

    path: str  # dotted, e.g. "world.cell"
    check: str  # a key of CHECKS, or "cross" (checked with other fields: no rule here)
    args: tuple
    why: str


def _resolve(ref: Ref):
    return getattr(importlib.import_module(ref.module), ref.name)


def _field_rule(path: str, rule: tuple, why: str) -> FieldRule:
    check, *bounds = rule
    if check != "cross" and check not in CHECKS:
        raise TypeError(f"{path}: unknown rule {rule!r} (one of {sorted(CHECKS)} or 'cross')")
    refs = {b.name: _resolve(b) for b in bounds if isinstance(b, Ref)}
    args = tuple(refs[b.name] if isinstance(b, Ref) else b for b in bounds)
    if check in ("one_of", "names_of") and not why:
        (names,) = args
        names = sorted(names) if isinstance(names, Mapping) else list(names)
        why = f"one of {names}" if check == "one_of" else f"a list of names from {names}"
    return FieldRule(path, check, args, why.format_map(refs) if refs else why)


def schema_rules(cls: type = Config, prefix: str = "") -> list[FieldRule]:
    """Every field rule of the schema, in declaration order, walking the sections (the fields
    whose default is a dataclass); a field without a rule (experiment, study) is not checked."""
    rules = []
    for f in dataclasses.fields(cls):
        if "rule" in f.metadata:
            rules.append(_field_rule(prefix + f.name, f.metadata["rule"], f.metadata["why"]))
        elif dataclasses.is_dataclass(f.default_factory):
            rules += schema_rules(f.default_factory, f"{prefix}{f.name}.")
    return rules


RULES = {r.path: r for r in schema_rules()}
"""The field rules by dotted path (built once, on import)."""


def _get(cfg, path: str):
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _passes(cfg: Config, path: str) -> bool:
    """Whether the field at path passes its own rule."""
    r = RULES[path]
    return r.check == "cross" or CHECKS[r.check](_get(cfg, path), *r.args)


def field_problems(cfg: Config) -> list[str]:
    """"field = value: why" for every field that fails its own rule, in declaration order."""
    return [f"{path} = {_get(cfg, path)!r}: {r.why}" for path, r in RULES.items()
            if not _passes(cfg, path)]


# -- stage 2: checks between fields -------------------------------------------------------------


def _check(problems, cond, name, value, why):
    """Append "name = value: why" to problems unless cond holds. cond may be a callable: it is
    evaluated here and counts as false when it raises (a str where a number belongs, inf
    where an int belongs, ...), so a hostile value gives a problem, never a traceback."""
    if callable(cond):
        try:
            cond = bool(cond())
        except Exception:
            cond = False
    if not cond:
        problems.append(f"{name} = {value!r}: {why}")


ORDERED = (  # (lower, upper, strict): when both are reals, lower <= upper (strict: <)
    ("perception.sigma_min", "perception.sigma_max", False),
    ("supervisor.eta_rel", "supervisor.eta_up", True),
    ("supervisor.h_rel", "supervisor.h_up", True),
)


def _ordered_problems(cfg: Config, p: list[str]) -> None:
    for lower, upper, strict in ORDERED:
        lo, hi = _get(cfg, lower), _get(cfg, upper)
        if _real(lo) and _real(hi):
            _check(p, lambda lo=lo, hi=hi, s=strict: lo < hi if s else lo <= hi, lower, lo,
                   f"must be {'<' if strict else '<='} {upper} = {hi!r}")


def _level_problems(cfg: Config, p: list[str]) -> None:
    """The supervisor's levels, when betas and v_maxs are both lists of numbers."""
    s = cfg.supervisor
    if not (_numbers(s.betas) and _numbers(s.v_maxs)):
        return
    betas, vs = list(s.betas), list(s.v_maxs)
    _check(p, 1 <= len(betas) <= 16, "supervisor.betas", betas, "needs 1 to 16 levels")
    _check(p, len(betas) == len(vs), "supervisor.betas", betas,
           f"{len(betas)} levels, but supervisor.v_maxs = {vs!r} has {len(vs)} entries "
           "(one speed per level)")
    _check(p, all(CHECKS["above"](b, 0, 100) for b in betas), "supervisor.betas", betas,
           "each in (0, 100]")
    _check(p, all(a <= b for a, b in itertools.pairwise(betas)), "supervisor.betas", betas,
           "must be non-decreasing")
    _check(p, all(CHECKS["closed"](v, TINY, 100) for v in vs), "supervisor.v_maxs", vs,
           f"each finite and in [{TINY:g}, 100] m/s")
    _check(p, all(a <= b for a, b in itertools.pairwise(vs)), "supervisor.v_maxs", vs,
           "must be non-decreasing")
    if _passes(cfg, "supervisor.speed_scale") and vs and all(_real(v) for v in vs):
        _check(p, lambda: max(level_speeds(s)) <= 100, "supervisor.speed_scale", s.speed_scale,
               f"scales max(supervisor.v_maxs) = {max(vs)!r} above 100 m/s")


def _step_problems(cfg: Config, p: list[str]) -> None:
    """The fields counted in steps of sim.dt, when sim.dt is valid."""
    sim, gamma = cfg.sim, cfg.robot.gamma
    if not _passes(cfg, "sim.dt"):
        return
    dt, horizon, deadlock = sim.dt, sim.horizon, sim.deadlock_time

    def finite_pos(v):
        return _num(v, 0, math.inf)

    _check(p, finite_pos(horizon) and dt <= horizon, "sim.horizon", horizon,
           f"must be finite and >= sim.dt = {dt!r}")
    _check(p, lambda: not finite_pos(horizon) or round(horizon / dt) <= 10**6, "sim.horizon",
           horizon, f"at most 10^6 steps of sim.dt = {dt!r}")
    _check(p, lambda: finite_pos(deadlock) and 1 <= round(deadlock / dt) <= 10**6,
           "sim.deadlock_time", deadlock,
           f"must be finite and 1 to 10^6 steps of sim.dt = {dt!r}")
    # (the discrete-time step of the guarantee: h(x + dt u) >= (1 - gamma dt) h(x))
    _check(p, lambda: not _passes(cfg, "robot.gamma") or gamma * dt < 1, "robot.gamma", gamma,
           f"robot.gamma * sim.dt = {gamma!r} * {dt!r} must be < 1 (the CBF "
           "condition of one Euler step, h(x + dt u) >= (1 - gamma dt) h(x), allows "
           "h < 0 otherwise)")


def _dynamics_problems(cfg: Config, p: list[str]) -> None:
    """A dynamics parameter set away from its default that the chosen dynamics does not take
    (a typo'd or leftover override), a barrier the dynamics does not have, and the double
    integrator's braking deceleration, which every level's acceleration box must hold with
    room to spare."""
    d = cfg.dynamics
    if not _passes(cfg, "dynamics.name"):
        return
    takes = parameters(d.name)
    for f in dataclasses.fields(d):
        if f.name == "name" or f.name in takes:
            continue
        value = getattr(d, f.name)
        _check(p, value == f.default, f"dynamics.{f.name}", value,
               f"is a parameter of {', '.join(n for n in DYNAMICS if f.name in parameters(n))}"
               f", not of dynamics.name = {d.name!r}")
    if "barrier" in takes:
        names = DYNAMICS[d.name].BARRIERS
        _check(p, d.barrier is None or d.barrier in names, "dynamics.barrier", d.barrier,
               f"must be null (the default, {names[0]!r}) or one of {list(names)} for "
               f"dynamics.name = {d.name!r}")
    if "braking" in takes:
        ab, s = d.braking, cfg.supervisor
        box = []
        if _numbers(s.v_maxs) and _real(s.speed_scale) and _passes(cfg, "dynamics.accel_ratio"):
            box = [d.accel_ratio * v for v in level_speeds(s)]
        _check(p, lambda: _num(ab, 0, 1e3, lo_open=True) and all(ab < a for a in box),
               "dynamics.braking", ab,
               f"must be finite, in (0, 1000] m/s^2 and below every level's acceleration "
               f"bound dynamics.accel_ratio * v_max = {[round(a, 6) for a in box]!r} (the "
               "barrier brakes at it, and the margin needs the rest)")


def cross_problems(cfg: Config) -> list[str]:
    """The checks between fields: orderings, the supervisor's levels, the fields counted in
    steps of sim.dt (horizon, deadlock_time, gamma * dt < 1) and seed + seeds."""
    p: list[str] = []
    _ordered_problems(cfg, p)
    _level_problems(cfg, p)
    _step_problems(cfg, p)
    _dynamics_problems(cfg, p)
    if _passes(cfg, "seed") and _passes(cfg, "seeds"):  # else its own rule has reported it
        _check(p, lambda: cfg.seed + cfg.seeds <= 2**31 - 1, "seed", cfg.seed,
               RULES["seed"].why)
    return p


# -- stage 3: the world's geometry and the sizes it implies -------------------------------------


def _build(cfg: Config) -> World:
    try:
        return build_world(cfg.world)
    except ValueError as e:  # e.g. a random world without a valid layout for this seed
        raise ConfigError([f"world.name = {cfg.world.name!r}: cannot build this world ({e})"]
                          ) from None


def world_problems(cfg: Config, world: World) -> list[str]:
    """Geometry problems of the built world, the start-goal distance, the Lipschitz tables'
    size (at most 2^28 values) and the active-cell window (inside the grid, at most 64 cells)."""
    w, sim = cfg.world, cfg.sim
    with np.errstate(over="ignore", invalid="ignore"):  # coordinates near 1e308
        p = list(geometry_problems(world))
    start, goal = np.asarray(world.start).tolist(), np.asarray(world.goal).tolist()
    _check(p, math.dist(start, goal) > sim.goal_tolerance, "world.goal", goal,
           f"within sim.goal_tolerance = {sim.goal_tolerance!r} m of world.start = {start}")
    dyn = make_dynamics(cfg.dynamics)
    offset = dyn.barrier_offset
    if offset > 0 and world.n_obstacles:
        m = np.asarray(world.obstacle_mask)
        gap = (np.linalg.norm(np.asarray(world.centers)[m] - np.asarray(start), axis=1)
               - np.asarray(world.barrier_radii)[m])
        _check(p, gap.min() >= offset, "world.start", start,
               f"is {gap.min():.3g} m clear of an obstacle's barrier radius, less than the "
               f"barrier point's offset {offset!r} m of dynamics.name = {cfg.dynamics.name!r}")
    nx, ny = grid_shape(world, w.cell)
    bins = len(dyn.speed_bins)
    size = nx * ny * bins * world.n_obstacles * 3 * dyn.error_blocks * w.n_pairs
    _check(p, size <= 2**28, "world.cell", w.cell,
           f"the Lipschitz tables would hold {size:.3g} values ({nx} x {ny} cells x {bins} "
           f"speed bin(s) x {world.n_obstacles} obstacles x {3 * dyn.error_blocks} x "
           f"world.n_pairs = {w.n_pairs}), more than "
           "2^28: use a larger world.cell or fewer world.n_pairs")
    half = half_width(cfg)
    win = window_size(w.cell, half)
    why = (f"the active-cell window would be {win} x {win} cells (half-width perception."
           f"confidence * sigma_max * robot.eps_scale + 2 sim.dt max(supervisor.v_maxs) = "
           f"{half:.3g} m)")
    _check(p, win <= min(nx, ny), "world.cell", w.cell,
           f"{why}, larger than the {nx} x {ny}-cell grid (the box x_hat +/- half-width "
           "must fit the workspace with a cell to spare): use a smaller world.cell, "
           "perception.sigma_max or robot.eps_scale")
    _check(p, win > min(nx, ny) or win <= 64, "world.cell", w.cell,
           f"{why}, more than 64 cells: use a larger world.cell or a smaller "
           "perception.sigma_max or robot.eps_scale")
    return p


# -- the entry points ---------------------------------------------------------------------------


def validate_job(cfg: Config) -> tuple[Config, World]:
    """Check every field's range and the world geometry; raise ConfigError listing all problems.
    -> (cfg, the world built for the geometry checks, for the sweep to reuse).

    Runs on the host before any compilation. Every number must be a finite real (NaN fails
    every check) within sane bounds that keep the compiled program's size reasonable (at most
    10^6 steps, 4096 pairs per cell, 16 levels, 10^7 seeds, Lipschitz tables of at most 2^28
    values, an active-cell window inside the grid and at most 64 cells wide).
    """
    p = field_problems(cfg) + cross_problems(cfg)
    if p:
        raise ConfigError(p)
    world = _build(cfg)
    p = world_problems(cfg, world)
    if p:
        raise ConfigError(p)
    return cfg, world


def validate(cfg: Config) -> Config:
    """:func:`validate_job` without the world it built; -> cfg."""
    return validate_job(cfg)[0]
