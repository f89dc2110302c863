"""A grid file's ``search:`` section: hyperparameter search over FL runs, on top of the grid's axes.

Each grid point (a method and its setting) gets its own search of ``num_samples`` trials over the
dimensions that apply to it, so that a scheduler prunes a method's samples against each other and the
best configuration is per method::

    search:
      metric: val/seen/epe3d     # a validation metric (data.val_share > 0): the test split is never searched on
      mode: min
      num_samples: 8             # trials per grid point (grid searcher: repeats of the choice grid)
      searcher: tpe              # random | grid (every choice combination) | tpe (Optuna's TPE, state resumable)
      seed: 0                    # the searcher's
      scheduler: {type: asha, grace_period: 2, reduction_factor: 3}   # none | asha | median | pbt
      space:
        train.lr: {loguniform: [1.0e-4, 1.0e-2]}
        fl.hparams.mu: {loguniform: [1.0e-3, 1.0e-1], when: {fl.algorithm: fedprox}}
        train.local_epochs: {choice: [1, 2]}
    then: {seeds: [0, 1, 2]}      # tune-then-evaluate: each point's best configuration, rerun with these seeds

Pure and Tune-agnostic: :mod:`actors.search` turns a :class:`SearchSpec` into Tune's search space,
searcher and scheduler. ASHA (Li et al., MLSys 2020) and median stopping prune over rounds
(``time_attr``: the rounds a trial has run); population-based training (Jaderberg et al., 2017) clones a
better trial's round checkpoint (global model, server optimiser, client states) and perturbs the searched
values.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from fedrsu.common.configtools import ConfigError

KINDS = ("choice", "uniform", "loguniform", "randint")
SEARCHERS = ("random", "grid", "tpe")
SCHEDULERS = ("none", "asha", "median", "pbt")
SEARCH_KEYS = {"metric", "mode", "num_samples", "searcher", "seed", "scheduler", "space"}
SCHEDULER_KEYS = {"type", "grace_period", "reduction_factor", "min_samples_required", "perturbation_interval",
                  "quantile_fraction", "resample_probability"}
VALIDATION_PREFIX = "val/"


@dataclass(frozen=True)
class Dimension:
    """One searched config key: ``kind`` over ``args`` (choice: the values; uniform, loguniform: low and high;
    randint: low and high, both included), for the grid points whose axes match ``when``."""

    key: str
    kind: str
    args: tuple[Any, ...]
    when: tuple[tuple[str, Any], ...] = ()

    def applies(self, axes: Mapping[str, Any]) -> bool:
        return all(axes.get(k) == v for k, v in self.when)

    def sample_values(self) -> list[Any]:
        """Values the dimension can take, to check against the config: every choice; a range's ends and middle as
        the distribution draws them (floats for uniform and loguniform, integers for randint)."""
        if self.kind == "choice":
            return list(self.args)
        low, high = self.args
        if self.kind == "randint":
            return [low, (low + high) // 2, high]
        mid = math.sqrt(low * high) if self.kind == "loguniform" else (low + high) / 2
        return [float(low), float(mid), float(high)]

    def describe(self) -> str:
        body = f"{self.kind}{list(self.args)}"
        return body + (" when " + ", ".join(f"{k}={v}" for k, v in self.when) if self.when else "")


@dataclass(frozen=True)
class SchedulerSpec:
    type: str = "none"
    grace_period: int = 1  # asha / median: rounds a trial runs before it can be stopped
    reduction_factor: float = 3.0  # asha: 1 / reduction_factor of a rung's trials go on
    min_samples_required: int = 3  # median: trials that reached a round before one can be stopped there
    perturbation_interval: int = 2  # pbt: rounds between exploit / explore steps
    quantile_fraction: float = 0.25  # pbt: the bottom share clones the top share
    resample_probability: float = 0.25  # pbt: a perturbed value is drawn afresh instead of scaled


@dataclass(frozen=True)
class SearchSpec:
    metric: str
    mode: str
    num_samples: int
    searcher: str
    scheduler: SchedulerSpec
    space: tuple[Dimension, ...]
    seed: int = 0
    then_seeds: tuple[int, ...] = ()

    def dims_for(self, axes: Mapping[str, Any]) -> list[Dimension]:
        return [d for d in self.space if d.applies(axes)]

    def trials_per_point(self, axes: Mapping[str, Any]) -> int:
        """Trials a grid point runs: ``num_samples``, times the choice grid's size under the grid searcher."""
        if self.searcher != "grid":
            return self.num_samples
        return self.num_samples * math.prod(len(d.args) for d in self.dims_for(axes) if d.kind == "choice")

    def most_trials_per_point(self) -> int:
        """An upper bound of :meth:`trials_per_point` over every grid point (every choice dimension counted), plus
        the ``then:`` reruns: what the trial limit is checked against before any point is expanded."""
        per_point = self.num_samples
        if self.searcher == "grid":
            per_point *= math.prod(len(d.args) for d in self.space if d.kind == "choice")
        return per_point + len(self.then_seeds)

    def describe(self) -> list[str]:
        sched = self.scheduler
        how = {"none": "none (every trial runs every round)",
               "asha": f"ASHA (grace {sched.grace_period} rounds, reduction factor {sched.reduction_factor:g})",
               "median": f"median stopping (grace {sched.grace_period} rounds, {sched.min_samples_required} samples)",
               "pbt": f"PBT (every {sched.perturbation_interval} rounds, quantile {sched.quantile_fraction:g}, "
                      f"resample {sched.resample_probability:g})"}[sched.type]
        lines = [f"search: {self.metric} ({self.mode}), {self.searcher} searcher (seed {self.seed}), {self.num_samples} "
                 f"samples per grid point, scheduler {how}"]
        lines += [f"  {d.key}: {d.describe()}" for d in self.space]
        if self.then_seeds:
            lines.append(f"then: each point's best configuration with seeds {list(self.then_seeds)}")
        return lines


def check_axis_values(entry: Mapping[str, Any], axes: Mapping[str, list[Any]], key: str, where: str) -> None:
    """Every key of ``entry`` is a grid axis and its value one of the axis's (ConfigError naming ``key.<axis>``)."""
    for axis, value in entry.items():
        if axis not in axes:
            raise ConfigError(f"{key}.{axis}", f"{where}: not a grid axis; axes: {', '.join(axes) or 'none'}")
        if value not in axes[axis]:
            raise ConfigError(f"{key}.{axis}", f"{where}: value {value!r} is not on the axis {axes[axis]}")


def _dimension(key: str, spec: Any, axes: Mapping[str, list[Any]], where: str) -> Dimension:
    if not isinstance(spec, Mapping):
        raise ConfigError(f"search.space.{key}", f"{where}: expected a mapping like {{loguniform: [1.0e-4, 1.0e-2]}}")
    when = spec.get("when", {})
    kinds = [k for k in spec if k != "when"]
    if len(kinds) != 1 or kinds[0] not in KINDS:
        raise ConfigError(f"search.space.{key}", f"{where}: give exactly one of {', '.join(KINDS)} (and optionally when), "
                          f"got {sorted(spec)}")
    kind, args = kinds[0], spec[kinds[0]]
    if not isinstance(args, list) or not args:
        raise ConfigError(f"search.space.{key}.{kind}", f"{where}: expected a non-empty list")
    if kind != "choice":
        if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
            raise ConfigError(f"search.space.{key}.{kind}", f"{where}: expected [low, high] numbers, got {args}")
        low, high = args
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ConfigError(f"search.space.{key}.{kind}", f"{where}: low must be below high, both finite, got {args}")
        if kind == "loguniform" and low <= 0:
            raise ConfigError(f"search.space.{key}.{kind}", f"{where}: loguniform needs low > 0, got {low}")
        if kind == "randint" and not all(isinstance(a, int) for a in args):
            raise ConfigError(f"search.space.{key}.{kind}", f"{where}: randint needs integers, got {args}")
    if not isinstance(when, Mapping):
        raise ConfigError(f"search.space.{key}.when", f"{where}: expected a mapping of grid axes to values")
    check_axis_values(when, axes, f"search.space.{key}.when", where)
    if key in axes:
        raise ConfigError(f"search.space.{key}", f"{where}: is a grid axis already; search it or sweep it, not both")
    return Dimension(key, kind, tuple(args), tuple(sorted(when.items())))


def _number(section: Mapping[str, Any], key: str, default: Any, low: float, where: str, integer: bool = False) -> Any:
    value = section.get(key, default)
    ok = isinstance(value, int if integer else (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value < low:
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"search.{key}" if "type" not in section else f"search.scheduler.{key}",
                          f"{where}: must be {kind} >= {low:g}, got {value!r}")
    return value


def load_search(data: Any, axes: Mapping[str, list[Any]], then: Any, where: str) -> SearchSpec:
    """The grid file's ``search:`` (and ``then:``) sections, checked; every error names its key and the file."""
    if not isinstance(data, Mapping):
        raise ConfigError("search", f"{where}: expected a mapping with metric, mode, space, ...")
    unknown = set(data) - SEARCH_KEYS
    if unknown:
        raise ConfigError(f"search.{sorted(unknown)[0]}", f"{where}: unknown key; known keys: {', '.join(sorted(SEARCH_KEYS))}")
    metric = data.get("metric")
    if not isinstance(metric, str) or not metric.startswith(VALIDATION_PREFIX):
        raise ConfigError("search.metric", f"{where}: must be a validation metric ({VALIDATION_PREFIX}..., e.g. "
                          f"val/seen/epe3d, with data.val_share > 0), got {metric!r}: a search on the test split "
                          "would report test results it was tuned on")
    mode = data.get("mode", "min")
    if mode not in ("min", "max"):
        raise ConfigError("search.mode", f"{where}: must be min or max, got {mode!r}")
    searcher = data.get("searcher", "random")
    if searcher not in SEARCHERS:
        raise ConfigError("search.searcher", f"{where}: must be one of {', '.join(SEARCHERS)}, got {searcher!r}")
    sched = data.get("scheduler", {}) or {}
    if isinstance(sched, str):
        sched = {"type": sched}
    if not isinstance(sched, Mapping) or set(sched) - SCHEDULER_KEYS:
        bad = sorted(set(sched) - SCHEDULER_KEYS) if isinstance(sched, Mapping) else sched
        raise ConfigError("search.scheduler", f"{where}: expected {{type: asha|median|pbt|none, ...}}; unknown {bad}")
    kind = sched.get("type", "none")
    if kind not in SCHEDULERS:
        raise ConfigError("search.scheduler.type", f"{where}: must be one of {', '.join(SCHEDULERS)}, got {kind!r}")
    scheduler = SchedulerSpec(
        kind, _number(sched, "grace_period", 1, 1, where, True), float(_number(sched, "reduction_factor", 3.0, 1.01, where)),
        _number(sched, "min_samples_required", 3, 1, where, True), _number(sched, "perturbation_interval", 2, 1, where, True),
        float(_number(sched, "quantile_fraction", 0.25, 0.0, where)), float(_number(sched, "resample_probability", 0.25, 0.0, where)))
    if scheduler.quantile_fraction > 0.5 or scheduler.resample_probability > 1:
        raise ConfigError("search.scheduler", f"{where}: quantile_fraction must be <= 0.5 and resample_probability <= 1")
    space = data.get("space")
    if not isinstance(space, Mapping) or not space:
        raise ConfigError("search.space", f"{where}: expected a mapping of config keys to dimensions")
    dims = tuple(_dimension(str(k), v, axes, where) for k, v in space.items())
    if kind == "pbt" and searcher == "tpe":
        raise ConfigError("search.searcher", f"{where}: population-based training explores by itself: use searcher random")
    seeds = ()
    if then is not None:
        if not isinstance(then, Mapping) or set(then) != {"seeds"} or not isinstance(then["seeds"], list) or not then["seeds"] \
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in then["seeds"]):
            raise ConfigError("then", f"{where}: expected {{seeds: [0, 1, 2]}} (non-negative integers)")
        seeds = tuple(then["seeds"])
    return SearchSpec(metric, mode, _number(data, "num_samples", 1, 1, where, True), searcher, scheduler, dims,
                      _number(data, "seed", 0, 0, where, True), seeds)


def sampled_overrides(spec: SearchSpec, axes: Mapping[str, Any], sampled: Mapping[str, Any]) -> dict[str, Any]:
    """The searched values a trial applies: those of the dimensions that apply to its grid point (plain Python
    numbers: numpy's as Tune and Optuna hand them out)."""
    out = {}
    for d in spec.dims_for(axes):
        value = sampled[d.key]
        out[d.key] = value.item() if hasattr(value, "item") else value
    return out


@dataclass
class PointResult:
    """The outcome of one grid point's search: its best trial's values and metric, and what the search ran."""

    point: str
    best: dict[str, Any] = field(default_factory=dict)
    best_metric: float = float("nan")
    trials: int = 0
    rounds_run: int = 0
    rounds_full: int = 0
    stopped: int = 0
