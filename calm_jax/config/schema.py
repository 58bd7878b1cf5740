"""Configuration schema (Hydra structured configs) and the ``conf/`` folder.

The dataclasses below are registered in Hydra's ConfigStore (see :func:`register_configs`), so a
typo or a wrong type fails at composition. :func:`.validate.validate` checks ranges and
geometry eagerly, before anything is compiled, and raises :class:`ConfigError` naming every bad
field and value.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CONF_PACKAGE = "calm_jax.conf"
"""The configs' package: the repository's top-level ``conf/``, which the build installs as
``calm_jax.conf`` (pyproject.toml's package-dir; its ``__init__.py`` makes it a package Hydra
reads), under an editable install and from a wheel alike."""

CONF_PATH = f"pkg://{CONF_PACKAGE}"
"""The apps' Hydra ``config_path``: the configs found through the installed package."""


def _conf_dir() -> str:
    """The folder :data:`CONF_PACKAGE` is read from; the repository's ``conf/`` where the
    package is not installed (the source tree on ``PYTHONPATH``)."""
    spec = importlib.util.find_spec(CONF_PACKAGE)
    if spec is not None and spec.submodule_search_locations:
        return str(Path(list(spec.submodule_search_locations)[0]).resolve())
    return str(Path(__file__).resolve().parents[2] / "conf")


CONF_DIR = _conf_dir()
"""The configs' folder, for ``initialize_config_dir``: the repository's ``conf/`` under an
editable install (``pip install -e .``), ``site-packages/calm_jax/conf`` under a wheel."""


class ConfigError(ValueError):
    """A configuration problem; ``problems`` lists one "field = value: reason" per issue."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("invalid configuration: " + "; ".join(self.problems))

    def __reduce__(self):  # pickled (a cluster chunk's results) with its problems
        return type(self), (self.problems,)


TINY = 1e-9
"""The smallest positive value a positive real field accepts: smaller ones underflow to 0 in the
float32 rollout."""


@dataclass(frozen=True)
class Ref:
    """A constant of a module this schema must not import (it imports jax), by module and name;
    :mod:`calm_jax.config.validate` resolves it."""

    module: str
    name: str


def checked(default: Any = dataclasses.MISSING, rule: tuple = (), why: str = "", *,
            factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose metadata declares its own check, which :mod:`.validate`
    applies: the value must pass ``rule`` or the problem "field = value: why" is reported.

    Rules (every number must be a real, not a bool, str or None, and never NaN):

    - ``("closed", lo, hi)``: finite, lo <= v <= hi; ``("above", lo, hi)``: finite, lo < v <= hi;
    - ``("at_least", lo)``: lo <= v, inf allowed;
    - ``("integer", lo, hi)``: an int or an integral float in [lo, hi];
    - ``("bool",)``: true or false; ``("numbers",)``: a list of numbers;
    - ``("point",)``: null or [x, y], both finite and in [-1e6, 1e6];
    - ``("one_of", ref)``: a str among the ref's names (an empty why reads "one of [...]");
    - ``("cross", field, ...)``: no check of its own; validate checks it with those fields.

    A :class:`Ref` bound is resolved by validate, and ``why`` may name it ("{T_MAX}"). Checks
    between fields (sigma_min <= sigma_max, the levels, steps of sim.dt, ...) live in validate.
    """
    return field(default=default, default_factory=factory,
                 metadata={"rule": rule, "why": why})


_POINT = ("point",), "must be null or two finite coordinates [x, y], each in [-1e6, 1e6] m"
_SIGMA = ("closed", TINY, 10), f"must be finite and in [{TINY:g}, 10] m"
_THRESHOLD = (("closed", -1e3, 1e3),
              "must be finite and in [-1e3, 1e3] (m, or m/s for eta with progress = rate)")


@dataclass
class WorldConf:
    """Which world and how its Lipschitz tables are built."""

    name: str = checked("gap", ("one_of", Ref("calm_jax.worlds.builders", "WORLD_BUILDERS")))
    obstacle_radius: float = checked(  # gap world: radius of the circles forming each opening [m]
        1.0, ("closed", 1e-3, 100), "must be finite and in [0.001, 100] m")
    spacing: float = checked(  # gap world: distance between successive openings [m]
        4.0, ("above", 0, 1000), "must be finite and in (0, 1000] m")
    cell: float = checked(  # Lipschitz grid cell size [m]
        0.5, ("closed", 1e-3, 1e3), "must be finite and in [0.001, 1000] m")
    n_pairs: int = checked(  # sampled pairs per cell (eq. 10)
        64, ("integer", 2, 4096), "must be an integer in [2, 4096]")
    certified: bool = checked(  # beta = 100 raised to the exact per-cell supremum (docs/design.md)
        True, ("bool",), "must be true or false")
    table_seed: int = checked(  # key of the table sampling (deterministic per world)
        0, ("integer", 0, 2**31 - 1), "must be an integer in [0, 2^31)")
    start: list[float] | None = checked(  # override the world's start [x, y] (route starts here)
        None, *_POINT)
    goal: list[float] | None = checked(  # override the world's goal [x, y] (route ends here)
        None, *_POINT)


@dataclass
class RobotConf:
    """Robot variant and the continuous parameters of its filter."""

    name: str = checked(  # r0 (MR-CBF), r1 (local error), r2 (CALM-CBF)
        "r0", ("one_of", Ref("calm_jax.core.constants", "ROBOT_NAMES")))
    gamma: float = checked(  # alpha(h) = gamma h
        1.0, ("closed", TINY, 1e6), f"must be finite and in [{TINY:g}, 1e+06]")
    gain: float = checked(  # nominal controller gain
        2.0, ("closed", TINY, 1e6), f"must be finite and in [{TINY:g}, 1e+06]")
    eps_scale: float = checked(  # multiplies the error radius (>= 1 keeps P1)
        1.0, ("closed", TINY, 1e3), f"must be finite and in [{TINY:g}, 1000]")


@dataclass
class DynamicsConf:
    """Which robot dynamics (:data:`calm_jax.dynamics.DYNAMICS`)."""

    name: str = checked("single_integrator", ("one_of", Ref("calm_jax.dynamics", "DYNAMICS")))
    # Parameters, each read only by the dynamics that has a field of its name
    # (calm_jax.dynamics.parameters); setting one another robot has no use for is an error.
    barrier: str | None = checked(  # the CBF (null: the robot's default; validate checks it)
        None, ("cross", "dynamics.name"), "")
    lookahead: float = checked(  # unicycle: look-ahead distance l (tracking, barrier point) [m]
        0.01, ("above", 0, 10), "must be finite and in (0, 10] m")
    v_min_ratio: float = checked(  # unicycle: v >= v_min_ratio * v_max (0: no reversing)
        -0.5, ("closed", -1, 1), "must be finite and in [-1, 1]")
    turn_ratio: float = checked(  # unicycle: |omega| <= turn_ratio * v_max [rad/m]
        30.0, ("above", 0, 1e3), "must be finite and in (0, 1000] rad/m")
    heading_error: float = checked(  # unicycle: the heading sensor's error bound [rad]
        0.05, ("closed", 0, 1), "must be finite and in [0, 1] rad")
    braking: float = checked(  # double integrator: a_b of the braking barrier [m/s^2]
        0.6, ("cross", "dynamics.accel_ratio", "supervisor.v_maxs"), "")
    alpha1: float = checked(  # double integrator: hocbf's psi_1 = h' + alpha1 h [1/s]
        2.0, ("closed", TINY, 1e3), f"must be finite and in [{TINY:g}, 1000] 1/s")
    accel_ratio: float = checked(  # double integrator: |a_i| <= accel_ratio * v_max [1/s]
        2.0, ("above", 0, 1e3), "must be finite and in (0, 1000] 1/s")
    table_speed: float = checked(  # double integrator: the last speed bin's |v| [m/s]
        1.6, ("above", 0, 1e3), "must be finite and in (0, 1000] m/s")
    velocity_error: float = checked(  # double integrator: the velocity sensor's bound [m/s]
        0.05, ("closed", 0, 10), "must be finite and in [0, 10] m/s")
    velocity_gain: float = checked(  # double integrator: a_nom = gain * (v_des - v) [1/s]
        4.0, ("closed", TINY, 1e3), f"must be finite and in [{TINY:g}, 1000] 1/s")


@dataclass
class PerceptionConf:
    sigma_min: float = checked(0.02, *_SIGMA)  # (<= sigma_max, calm_jax.config.validate)
    sigma_max: float = checked(0.1, *_SIGMA)
    s_max: float = checked(  # beacon range [m]
        6.0, ("closed", TINY, 1e4), f"must be finite and in [{TINY:g}, 1e4] m")
    confidence: float = checked(  # eps = confidence * sigma (eq. 19)
        3.0, ("closed", TINY, 100), f"must be finite and in [{TINY:g}, 100]")
    noise_trunc: float = checked(  # clip estimation errors at noise_trunc * sigma(x)
        math.inf, ("at_least", TINY), f">= {TINY:g} (inf: no truncation)")


@dataclass
class SupervisorConf:
    """Definition 3; levels (beta_i, v_max_i) from the most permissive to the most conservative.
    Besides each field's own check, the levels are checked together (calm_jax.config.validate)."""

    betas: list[float] = checked(factory=lambda: [40.0, 60.0, 80.0, 100.0], rule=("numbers",),
                                 why="must be a list of numbers")
    v_maxs: list[float] = checked(factory=lambda: [0.6, 0.7, 0.85, 1.0], rule=("numbers",),
                                  why="must be a list of numbers")
    T: int = checked(  # progress window [steps] (0.1 s)
        5, ("integer", 1, Ref("calm_jax.model.supervisor", "T_MAX")),
        "must be in [1, {T_MAX}] steps")
    T_hold: int = checked(  # hold time [steps] (0.1 s)
        5, ("integer", 1, 10**6), "must be in [1, 10^6] steps")
    eta_rel: float = checked(0.02, *_THRESHOLD)  # relax if progress over T < eta_rel [m] ...
    eta_up: float = checked(0.05, *_THRESHOLD)  # ... up if progress over T > eta_up [m]
    h_rel: float = checked(0.02, *_THRESHOLD)  # relax if robust clearance < h_rel [m] ...
    h_up: float = checked(0.06, *_THRESHOLD)  # ... up if robust clearance > h_up [m]
    progress: str = checked(  # Pi_T reading: distance [m] over T, or rate [m/s] (eta's unit)
        "distance", ("one_of", Ref("calm_jax.model.supervisor", "READINGS")))
    progress_source: str = checked(  # estimate (raw x_hat), filtered (EMA of x_hat), odometry
        "estimate", ("one_of", Ref("calm_jax.model.supervisor", "SOURCES")))
    progress_smoothing: float = checked(  # the filtered source's weight per step, in (0, 1]
        0.2, ("above", 0, 1), "must be finite and in (0, 1]")
    speed_scale: float = checked(  # multiplies every level's v_max (a sweeper tunes it as one)
        1.0, ("closed", TINY, 100), f"must be finite and in [{TINY:g}, 100]")


def level_speeds(s: SupervisorConf) -> list[float]:
    """The levels' speed caps v_max_i [m/s]: ``v_maxs`` times ``speed_scale``."""
    return [v * s.speed_scale for v in s.v_maxs]


@dataclass
class SimConf:
    horizon: float = checked(60.0, ("cross", "sim.dt"))  # [s]
    dt: float = checked(0.02, ("above", 0, 1), "must be finite and in (0, 1] s")  # [s] (50 Hz)
    working_set: int = checked(  # rows per round of the filter's exact working-set solve (>= 3)
        4, ("integer", 3, 4096), "must be an integer in [3, 4096]")
    deadlock_time: float = checked(  # no route progress of deadlock_progress for this long [s]
        5.0, ("cross", "sim.dt"))
    deadlock_progress: float = checked(  # [m]
        0.25, ("closed", 0, 1e3), "must be finite and in [0, 1e3] m")
    goal_tolerance: float = checked(  # [m]
        0.25, ("closed", TINY, 1e3), f"must be finite and in [{TINY:g}, 1e3] m")
    record: bool = checked(False, ("bool",), "must be true or false")  # per-step records (figures)
    animate: bool = checked(  # write rollout.gif into the job folder (keeps per-step records)
        False, ("bool",), "must be true or false")
    animate_seeds: int = checked(  # seeds > 1: animate the first this many
        3, ("integer", 1, 100), "must be an integer in [1, 100]")


FAILURE_STATUSES = ("collided", "deadlocked", "timeout", "nonfinite", "infeasible_steps",
                    "window_uncovered", "below_beta_100")
"""Status names (calm_jax.model.status, and timeout) an objective may count as a failed run."""


@dataclass
class ObjectiveConf:
    """What a job returns to a Hydra sweeper (Optuna, ...): empty ``metrics`` (the default)
    returns the metrics dict as always; one name returns a float, several a list (a
    multi-objective sweep). Per seed, a run whose status has a name in ``failed``, or whose
    metric is null or not finite, counts as ``penalty``; the value is ``statistic`` over the
    job's seeds (calm_jax.run.report.objective_value)."""

    metrics: list[str] = checked(
        factory=list, rule=("names_of", Ref("calm_jax.run.report", "OBJECTIVE_KEYS")))
    statistic: str = checked(
        "mean", ("one_of", Ref("calm_jax.run.report", "STATISTICS")))
    penalty: float = checked(  # choose it worse than any real value (sign: the direction)
        1.0e3, ("closed", -1e12, 1e12), "must be finite and in [-1e12, 1e12]")
    failed: list[str] = checked(
        factory=lambda: ["collided", "deadlocked", "timeout", "nonfinite"],
        rule=("names_of", FAILURE_STATUSES))


@dataclass
class StudyConf:
    """A seed study (``calm-jax-study``): robots x random cluttered worlds x noise seeds,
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
    out: str | None = None  # output folder (default: the Hydra run folder); its shards/ resume
    figure: bool = True  # write study.png
    launcher: str = "local"  # local | submitit_local | submitit_slurm (calm_jax.run.shards)
    workers: int = 4  # submitit: shards running at once (Slurm: the array's parallelism)
    submitit: dict[str, Any] = field(default_factory=dict)  # more submitit parameters


@dataclass
class Config:
    world: WorldConf = field(default_factory=WorldConf)
    robot: RobotConf = field(default_factory=RobotConf)
    dynamics: DynamicsConf = field(default_factory=DynamicsConf)
    perception: PerceptionConf = field(default_factory=PerceptionConf)
    supervisor: SupervisorConf = field(default_factory=SupervisorConf)
    sim: SimConf = field(default_factory=SimConf)
    seed: int = checked(  # (seed + seeds <= 2^31 - 1 is checked with seeds, config.validate)
        0, ("integer", 0, 2**31 - 1), "must be an integer in [0, 2^31 - seeds)")
    seeds: int = checked(  # a vectorised seed axis inside one job: seeds seed .. seed + seeds - 1
        1, ("integer", 1, 10**7), "must be an integer in [1, 10^7]")
    objective: ObjectiveConf = field(default_factory=ObjectiveConf)
    experiment: Any = None  # set by experiment/ deltas (their name)
    study: StudyConf | None = None  # set by +study=seeds (calm_jax.run.study)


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


def replace(cfg: Config, **changes) -> Config:
    """A copy of cfg with dotted-path changes, e.g. replace(cfg, **{"robot.name": "r2"})."""
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if rest:
            cfg = dataclasses.replace(cfg, **{head: replace(getattr(cfg, head), **{rest: value})})
        else:
            cfg = dataclasses.replace(cfg, **{head: value})
    return cfg
