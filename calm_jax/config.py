"""Configuration schema (Hydra structured configs), validation and conversion to parameters.

The dataclasses below are registered in Hydra's ConfigStore (see :func:`register_configs`), so a
typo or a wrong type fails at composition. :func:`validate` checks ranges and geometry eagerly,
before anything is compiled, and raises :class:`ConfigError` naming every bad field and value.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calm_jax.supervisor import READINGS, SOURCES, T_MAX


class ConfigError(ValueError):
    """A configuration problem; ``problems`` lists one "field = value: reason" per issue."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid configuration: " + "; ".join(self.problems))


@dataclass
class WorldConf:
    """Which world and how its Lipschitz tables are built."""

    name: str = "gap"
    obstacle_radius: float = 1.0  # gap world: radius of the circles forming each opening [m]
    spacing: float = 4.0  # gap world: distance between successive openings [m]
    cell: float = 0.5  # Lipschitz grid cell size [m]
    n_pairs: int = 64  # sampled pairs per cell (eq. 10)
    certified: bool = True  # raise beta = 100 to the exact per-cell supremum (DESIGN §6)
    table_seed: int = 0  # key of the table sampling (deterministic per world)
    start: list[float] | None = None  # override the world's start [x, y] (route starts here)
    goal: list[float] | None = None  # override the world's goal [x, y] (route ends here)


@dataclass
class RobotConf:
    """Robot variant and the continuous parameters of its filter."""

    name: str = "r0"  # r0 (MR-CBF), r1 (local error), r2 (CALM-CBF)
    gamma: float = 1.0  # alpha(h) = gamma h
    gain: float = 2.0  # nominal controller gain
    eps_scale: float = 1.0  # multiplies the error radius (>= 1 keeps P1)


@dataclass
class PerceptionConf:
    sigma_min: float = 0.02
    sigma_max: float = 0.1
    s_max: float = 6.0  # beacon range [m]
    confidence: float = 3.0  # eps = confidence * sigma (eq. 19)
    noise_trunc: float = math.inf  # clip estimation errors at noise_trunc * sigma(x)


@dataclass
class SupervisorConf:
    """Definition 3; levels (beta_i, v_max_i) from the most permissive to the most conservative."""

    betas: list[float] = field(default_factory=lambda: [40.0, 60.0, 80.0, 100.0])
    v_maxs: list[float] = field(default_factory=lambda: [0.6, 0.7, 0.85, 1.0])
    T: int = 5  # progress window [steps] (0.1 s)
    T_hold: int = 5  # hold time [steps] (0.1 s)
    eta_rel: float = 0.02  # relax if progress over T < eta_rel [m] ...
    eta_up: float = 0.05  # ... up if progress over T > eta_up [m]
    h_rel: float = 0.02  # relax if robust clearance < h_rel [m] ...
    h_up: float = 0.06  # ... up if robust clearance > h_up [m]
    progress: str = "distance"  # Pi_T reading: distance [m] over T, or rate [m/s] (eta's unit)
    progress_source: str = "estimate"  # estimate (raw x_hat), filtered (EMA of x_hat), odometry
    progress_smoothing: float = 0.2  # the filtered source's weight per step, in (0, 1]


@dataclass
class SimConf:
    horizon: float = 60.0  # [s]
    dt: float = 0.02  # [s] (50 Hz)
    working_set: int = 4  # rows per round of the filter's exact working-set solve (>= 3)
    deadlock_time: float = 5.0  # no route progress of deadlock_progress for this long [s]
    deadlock_progress: float = 0.25  # [m]
    goal_tolerance: float = 0.25  # [m]
    record: bool = False  # keep per-step records (figures)


@dataclass
class StudyConf:
    """A seed study (``python -m calm_jax.study``): robots x random cluttered worlds x noise seeds,
    run in chunks of worlds; the base config supplies perception, supervisor, sim and the
    world's cell / n_pairs / certified."""

    n: int = 1000  # total runs, enumerated world-major, then noise seed, then robot
    robots: list[str] = field(default_factory=lambda: ["r0", "r1", "r2"])
    seeds_per_world: int = 4  # noise seeds per (world, robot); shared by the robots
    world_seed: int = 0  # worlds world_seed, world_seed + 1, ... (random_cluttered_world)
    seed: int = 0  # noise seed of world i, seed index s: seed + i * seeds_per_world + s
    min_opening: float = 1.75  # random worlds: narrowest opening on the route >= this [m]
    n_obstacles: int = 36  # random worlds: circles per world
    chunk_worlds: int = 16  # worlds (and their Lipschitz tables) in memory at once
    table_batch: int = 2  # worlds whose tables are built in one vmap (memory of the build)
    n_global_pairs: int = 2000  # pairs of the global constants (certified: only rounding)
    out: str | None = None  # output folder (default: the Hydra run folder)
    figure: bool = True  # write study.png


@dataclass
class Config:
    world: WorldConf = field(default_factory=WorldConf)
    robot: RobotConf = field(default_factory=RobotConf)
    perception: PerceptionConf = field(default_factory=PerceptionConf)
    supervisor: SupervisorConf = field(default_factory=SupervisorConf)
    sim: SimConf = field(default_factory=SimConf)
    seed: int = 0
    seeds: int = 1  # a vectorised seed axis inside one job: seeds seed .. seed + seeds - 1
    experiment: Any = None  # set by experiment/ deltas (their name)
    study: StudyConf | None = None  # set by +study=seeds (calm_jax.study)


ROBOT_NAMES = ("r0", "r1", "r2")


def register_configs() -> None:
    """Register the schema in Hydra's ConfigStore (called before composition)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="calm_schema", node=Config)


def to_config(cfg: Any) -> Config:
    """A composed DictConfig (or a Config) -> a plain :class:`Config` object."""
    if isinstance(cfg, Config):
        return cfg
    from omegaconf import OmegaConf

    c = OmegaConf.merge(OmegaConf.structured(Config), cfg)
    return OmegaConf.to_object(c)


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


def validate(cfg: Config) -> Config:
    """Check every field's range and the world geometry; raise ConfigError listing all problems.

    Runs on the host before any compilation. Every number must be a finite real (NaN fails
    every check) within sane bounds that keep the compiled program's size reasonable (at most
    10^6 steps, 4096 pairs per cell, 16 levels, 10^7 seeds, Lipschitz tables of at most 2^28
    values, an active-cell window inside the grid and at most 64 cells wide).
    """
    from calm_jax.lipschitz import grid_shape, window_size
    from calm_jax.world import WORLD_BUILDERS, build_world, geometry_problems

    def safe(pred):  # a predicate that is false where it raises (huge ints, odd types)
        def f(*args, **kw):
            try:
                return bool(pred(*args, **kw))
            except Exception:
                return False
        return f

    @safe
    def real(v):  # a real number: not a bool, str, list, None
        return (isinstance(v, (int, float, np.integer, np.floating))
                and not isinstance(v, (bool, np.bool_)))

    @safe
    def num(v, lo, hi, *, lo_open=True, finite=True):  # real, not NaN, in (lo, hi] or [lo, hi]
        return (real(v) and not math.isnan(v) and (math.isfinite(v) or not finite)
                and (lo < v if lo_open else lo <= v) and v <= hi)

    TINY = 1e-9  # positive floats: smaller ones underflow to 0 in the float32 rollout

    def pos(v, hi):  # finite, in [TINY, hi]
        return num(v, TINY, hi, lo_open=False)

    @safe
    def integer(v, lo, hi):  # an int (or an integral float) in [lo, hi]
        return real(v) and lo <= v <= hi and float(v).is_integer()

    @safe
    def seq(v):  # a list of real numbers
        return (isinstance(v, (list, tuple, np.ndarray)) and not isinstance(v, str)
                and all(real(x) for x in v))

    @safe
    def point(v):  # None, or [x, y] finite, |x|, |y| <= 1e6
        return v is None or (seq(v) and len(v) == 2 and all(abs(x) <= 1e6 for x in v))

    p: list[str] = []
    w, r, pe, s, sim = cfg.world, cfg.robot, cfg.perception, cfg.supervisor, cfg.sim
    # world
    _check(p, lambda: isinstance(w.name, str) and w.name in WORLD_BUILDERS, "world.name",
           w.name, f"one of {sorted(WORLD_BUILDERS)}")
    _check(p, num(w.obstacle_radius, 1e-3, 100, lo_open=False), "world.obstacle_radius",
           w.obstacle_radius, "must be finite and in [0.001, 100] m")
    _check(p, num(w.spacing, 0, 1000), "world.spacing", w.spacing,
           "must be finite and in (0, 1000] m")
    _check(p, num(w.cell, 1e-3, 1e3, lo_open=False), "world.cell", w.cell,
           "must be finite and in [0.001, 1000] m")
    _check(p, integer(w.n_pairs, 2, 4096), "world.n_pairs", w.n_pairs,
           "must be an integer in [2, 4096]")
    _check(p, isinstance(w.certified, (bool, np.bool_)), "world.certified", w.certified,
           "must be true or false")
    _check(p, integer(w.table_seed, 0, 2**31 - 1), "world.table_seed", w.table_seed,
           "must be an integer in [0, 2^31)")
    for name in ("start", "goal"):
        v = getattr(w, name)
        _check(p, lambda v=v: point(v), f"world.{name}", v,
               "must be null or two finite coordinates [x, y], each in [-1e6, 1e6] m")
    # robot
    _check(p, lambda: isinstance(r.name, str) and r.name in ROBOT_NAMES, "robot.name", r.name,
           f"one of {list(ROBOT_NAMES)}")
    for name, hi in (("gamma", 1e6), ("gain", 1e6), ("eps_scale", 1e3)):
        v = getattr(r, name)
        _check(p, pos(v, hi), f"robot.{name}", v, f"must be finite and in [{TINY:g}, {hi:g}]")
    # perception
    _check(p, pos(pe.sigma_min, 10), "perception.sigma_min", pe.sigma_min,
           f"must be finite and in [{TINY:g}, 10] m")
    _check(p, pos(pe.sigma_max, 10), "perception.sigma_max", pe.sigma_max,
           f"must be finite and in [{TINY:g}, 10] m")
    if real(pe.sigma_min) and real(pe.sigma_max):
        _check(p, pe.sigma_min <= pe.sigma_max, "perception.sigma_min", pe.sigma_min,
               f"must be <= perception.sigma_max = {pe.sigma_max!r}")
    _check(p, pos(pe.s_max, 1e4), "perception.s_max", pe.s_max,
           f"must be finite and in [{TINY:g}, 1e4] m")
    _check(p, pos(pe.confidence, 100), "perception.confidence", pe.confidence,
           f"must be finite and in [{TINY:g}, 100]")
    _check(p, num(pe.noise_trunc, TINY, math.inf, lo_open=False, finite=False),
           "perception.noise_trunc", pe.noise_trunc, f">= {TINY:g} (inf: no truncation)")
    # supervisor
    betas_ok, vs_ok = seq(s.betas), seq(s.v_maxs)
    _check(p, betas_ok, "supervisor.betas", s.betas, "must be a list of numbers")
    _check(p, vs_ok, "supervisor.v_maxs", s.v_maxs, "must be a list of numbers")
    if betas_ok and vs_ok:
        betas, vs = list(s.betas), list(s.v_maxs)
        _check(p, 1 <= len(betas) <= 16, "supervisor.betas", betas, "needs 1 to 16 levels")
        _check(p, len(betas) == len(vs), "supervisor.betas", betas,
               f"{len(betas)} levels, but supervisor.v_maxs = {vs!r} has {len(vs)} entries "
               "(one speed per level)")
        _check(p, all(num(b, 0, 100) for b in betas), "supervisor.betas", betas,
               "each in (0, 100]")
        _check(p, all(a <= b for a, b in itertools.pairwise(betas)), "supervisor.betas", betas,
               "must be non-decreasing")
        _check(p, all(pos(v, 100) for v in vs), "supervisor.v_maxs", vs,
               f"each finite and in [{TINY:g}, 100] m/s")
        _check(p, all(a <= b for a, b in itertools.pairwise(vs)), "supervisor.v_maxs", vs,
               "must be non-decreasing")
    _check(p, integer(s.T, 1, T_MAX), "supervisor.T", s.T, f"must be in [1, {T_MAX}] steps")
    _check(p, lambda: s.progress in READINGS, "supervisor.progress", s.progress,
           f"one of {list(READINGS)}")
    _check(p, lambda: s.progress_source in SOURCES, "supervisor.progress_source",
           s.progress_source, f"one of {list(SOURCES)}")
    _check(p, num(s.progress_smoothing, 0, 1), "supervisor.progress_smoothing",
           s.progress_smoothing, "must be finite and in (0, 1]")
    _check(p, integer(s.T_hold, 1, 10**6), "supervisor.T_hold", s.T_hold,
           "must be in [1, 10^6] steps")
    for name in ("eta_rel", "eta_up", "h_rel", "h_up"):
        v = getattr(s, name)
        _check(p, num(v, -1e3, 1e3, lo_open=False), f"supervisor.{name}", v,
               "must be finite and in [-1e3, 1e3] (m, or m/s for eta with progress = rate)")
    if real(s.eta_rel) and real(s.eta_up):
        _check(p, s.eta_rel < s.eta_up, "supervisor.eta_rel", s.eta_rel,
               f"must be < supervisor.eta_up = {s.eta_up!r}")
    if real(s.h_rel) and real(s.h_up):
        _check(p, s.h_rel < s.h_up, "supervisor.h_rel", s.h_rel,
               f"must be < supervisor.h_up = {s.h_up!r}")
    # sim
    dt_ok = num(sim.dt, 0, 1)
    _check(p, dt_ok, "sim.dt", sim.dt, "must be finite and in (0, 1] s")
    if dt_ok:
        _check(p, num(sim.horizon, 0, math.inf) and sim.dt <= sim.horizon, "sim.horizon",
               sim.horizon, f"must be finite and >= sim.dt = {sim.dt!r}")
        _check(p, lambda: not num(sim.horizon, 0, math.inf)
               or round(sim.horizon / sim.dt) <= 10**6, "sim.horizon", sim.horizon,
               f"at most 10^6 steps of sim.dt = {sim.dt!r}")
        _check(p, lambda: num(sim.deadlock_time, 0, math.inf)
               and 1 <= round(sim.deadlock_time / sim.dt) <= 10**6, "sim.deadlock_time",
               sim.deadlock_time, f"must be finite and 1 to 10^6 steps of sim.dt = {sim.dt!r}")
        # (the discrete-time step of the guarantee: h(x + dt u) >= (1 - gamma dt) h(x))
        _check(p, lambda: not pos(r.gamma, 1e6) or r.gamma * sim.dt < 1, "robot.gamma", r.gamma,
               f"robot.gamma * sim.dt = {r.gamma!r} * {sim.dt!r} must be < 1 (the CBF "
               "condition of one Euler step, h(x + dt u) >= (1 - gamma dt) h(x), allows "
               "h < 0 otherwise)")
    _check(p, integer(sim.working_set, 3, 4096), "sim.working_set", sim.working_set,
           "must be an integer in [3, 4096]")
    _check(p, num(sim.deadlock_progress, 0, 1e3, lo_open=False), "sim.deadlock_progress",
           sim.deadlock_progress, "must be finite and in [0, 1e3] m")
    _check(p, pos(sim.goal_tolerance, 1e3), "sim.goal_tolerance", sim.goal_tolerance,
           f"must be finite and in [{TINY:g}, 1e3] m")
    _check(p, isinstance(sim.record, (bool, np.bool_)), "sim.record", sim.record,
           "must be true or false")
    # seeds
    _check(p, integer(cfg.seeds, 1, 10**7), "seeds", cfg.seeds,
           "must be an integer in [1, 10^7]")
    _check(p, integer(cfg.seed, 0, 2**31 - 1)
           and (not integer(cfg.seeds, 1, 10**7) or cfg.seed + cfg.seeds <= 2**31 - 1),
           "seed", cfg.seed, "must be an integer in [0, 2^31 - seeds)")
    if p:
        raise ConfigError(p)
    # geometry and the sizes it implies
    try:
        world = build_world(w)
    except ValueError as e:  # e.g. a random world without a valid layout for this seed
        raise ConfigError([f"world.name = {w.name!r}: cannot build this world ({e})"]) from None
    with np.errstate(over="ignore", invalid="ignore"):  # coordinates near 1e308
        p += geometry_problems(world)
    start, goal = np.asarray(world.start).tolist(), np.asarray(world.goal).tolist()
    _check(p, math.dist(start, goal) > sim.goal_tolerance, "world.goal", goal,
           f"within sim.goal_tolerance = {sim.goal_tolerance!r} m of world.start = {start}")
    nx, ny = grid_shape(world, w.cell)
    size = nx * ny * world.n_obstacles * 3 * w.n_pairs
    _check(p, size <= 2**28, "world.cell", w.cell,
           f"the Lipschitz tables would hold {size:.3g} values ({nx} x {ny} cells x "
           f"{world.n_obstacles} obstacles x 3 x world.n_pairs = {w.n_pairs}), more than "
           "2^28: use a larger world.cell or fewer world.n_pairs")
    half = pe.confidence * pe.sigma_max * r.eps_scale + 2 * sim.dt * max(s.v_maxs)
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
    if p:
        raise ConfigError(p)
    return cfg


def replace(cfg: Config, **changes) -> Config:
    """A copy of cfg with dotted-path changes, e.g. replace(cfg, **{"robot.name": "r2"})."""
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if rest:
            cfg = dataclasses.replace(cfg, **{head: replace(getattr(cfg, head), **{rest: value})})
        else:
            cfg = dataclasses.replace(cfg, **{head: value})
    return cfg
