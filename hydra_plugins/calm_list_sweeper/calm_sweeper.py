"""``hydra/sweeper=calm``: Hydra's basic sweeper plus one-at-a-time designs.

Command-line sweeps and ``hydra.sweeper.params`` behave exactly as with the basic sweeper
(cartesian product). Additionally ``hydra.sweeper.one_at_a_time`` maps keys to lists of values
(a YAML list, or a sweep string such as ``1,5,25`` or ``range(1,4)``): for each key in order,
one job per value with every other key at its default; the design is the union over the keys.
When both are given, every cartesian combination is crossed with the one-at-a-time design (a
one-at-a-time key replaces that key's cartesian or fixed override in its jobs).

All jobs go to the launcher in ONE ``launch`` call (so the batched launcher runs the sweep as
one batched rollout) unless ``max_batch_size`` is set, as with the basic sweeper.
"""

# no `from __future__ import annotations`: Hydra's plugin scan executes this module before
# it is in sys.modules, and dataclasses cannot resolve string annotations then.
import itertools
import logging
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import OmegaConf

log = logging.getLogger(__name__)


@dataclass
class CalmSweeperConf:
    _target_: str = "hydra_plugins.calm_list_sweeper.calm_sweeper.CalmSweeper"
    max_batch_size: int | None = None
    params: dict[str, str] | None = None
    # key -> list of values (or a sweep string): one job per value, other keys at default
    one_at_a_time: dict[str, Any] | None = None


ConfigStore.instance().store(
    group="hydra/sweeper", name="calm", node=CalmSweeperConf, provider="calm_jax"
)


def _value_str(v: Any) -> str:
    """A Python value (from YAML) as the right-hand side of a Hydra override."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_value_str(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_value_str(x)}" for k, x in v.items()) + "}"
    return str(v)


class CalmSweeper(BasicSweeper):
    def __init__(
        self,
        max_batch_size: int | None = None,
        params: dict[str, str] | None = None,
        one_at_a_time: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(max_batch_size=max_batch_size, params=params)
        if OmegaConf.is_config(one_at_a_time):
            one_at_a_time = OmegaConf.to_container(one_at_a_time, resolve=True)
        self.one_at_a_time: dict[str, Any] = dict(one_at_a_time or {})

    def _parser(self) -> OverridesParser:
        loader = self.hydra_context.config_loader if self.hydra_context is not None else None
        return OverridesParser.create(config_loader=loader)

    def _one_at_a_time_design(self) -> list[tuple[str, str]]:
        """[(key, "key=value"), ...]: one entry per job of the one-at-a-time design."""
        parser = self._parser()
        design = []
        for key, values in self.one_at_a_time.items():
            if isinstance(values, str):
                ov = parser.parse_override(f"{key}={values}")
                if ov.is_sweep_override():
                    if not ov.is_discrete_sweep():
                        raise HydraException(
                            f"hydra.sweeper.one_at_a_time.{key}: {values!r} is not a discrete "
                            "sweep")
                    strs = list(ov.sweep_string_iterator())
                else:
                    strs = [ov.get_value_element_as_str()]
            elif isinstance(values, (list, tuple)):
                strs = [_value_str(v) for v in values]
            else:
                strs = [_value_str(values)]
            if not strs:
                raise HydraException(f"hydra.sweeper.one_at_a_time.{key}: no values")
            design += [(key, f"{key}={s}") for s in strs]
        return design

    @staticmethod
    def _cartesian(overrides: list[Override]) -> list[OrderedDict[str, str]]:
        """The basic sweeper's cartesian product, each job as key -> override string."""
        axes: OrderedDict[str, list[str]] = OrderedDict()
        for override in overrides:
            key = override.get_key_element()
            if override.is_sweep_override():
                if not override.is_discrete_sweep():
                    assert override.value_type is not None
                    raise HydraException(
                        f"{CalmSweeper.__name__} does not support sweep type : "
                        f"{override.value_type.name}")
                axes[key] = [f"{key}={val}" for val in override.sweep_string_iterator()]
            else:
                axes[key] = [f"{key}={override.get_value_element_as_str()}"]
        keys = list(axes)
        return [OrderedDict(zip(keys, combo, strict=True))
                for combo in itertools.product(*axes.values())]

    def all_jobs(self, overrides: list[Override]) -> list[list[str]]:
        """Every job's override list, in launch order."""
        cart = self._cartesian(overrides)
        design = self._one_at_a_time_design()
        if not design:
            return [list(job.values()) for job in cart]
        jobs = []
        for job in cart:
            for key, ov in design:
                j = OrderedDict(job)
                j[key] = ov
                jobs.append(list(j.values()))
        return jobs

    def job_list(self, arguments: list[str]) -> list[list[str]]:
        """The jobs a sweep with these command-line arguments launches (params included),
        without launching them."""
        params_conf = self._parse_config() + list(arguments)
        return self.all_jobs(self._parser().parse_overrides(params_conf))

    # BasicSweeper.sweep calls self.split_arguments(overrides, self.max_batch_size)
    def split_arguments(  # type: ignore[override]
        self, overrides: list[Override], max_batch_size: int | None
    ) -> list[list[list[str]]]:
        jobs = self.all_jobs(overrides)
        log.info(f"Sweep of {len(jobs)} jobs")
        if max_batch_size is None or max_batch_size == -1:
            return [jobs]
        assert max_batch_size > 0
        return [jobs[i:i + max_batch_size] for i in range(0, len(jobs), max_batch_size)]
