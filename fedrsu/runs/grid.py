"""Sweep grids: a YAML file naming a scale preset, a base config and axes whose cross product are trials.

```yaml
name: paper_gfl
experiment: fedrsu-paper_gfl    # MLflow experiment (default: fedrsu-<name>)
preset: paper                   # scale preset: sweeps/presets/paper.yaml (``--preset laptop`` switches it)
base:                           # ExperimentConfig overrides shared by every trial
  model: {backbone: flowstep3d}
grid:                           # dotted config key -> values (full cross product)
  fl.algorithm: [fedavg, local, central]
  fl.participation: [1.0, 0.5]
  seed: [0, 1, 2]
exclude:                        # optional: drop the trials matching every key of an entry
  - {fl.algorithm: central, fl.participation: 0.5}
```

A preset (``presets/<name>.yaml`` next to the grid file) holds the *scale* of a run (rounds,
points, model size, batch, data size) under ``config:``; the grid's ``base`` holds what the
experiment *is* (clients, backbone, loss). A key set in both is an error naming it, so
switching ``--preset`` never silently keeps a value from the other scale. Precedence:
preset < base < axes < ``--set`` overrides. Every trial's config is built and validated
before anything starts, so a typo in a grid fails in the driver with the key named, not
hours later in a worker: each value of the preset, the base, every axis and every ``--set``
is checked on its own first (the error says where it came from), then every trial as a whole.

A trial that would repeat an earlier one exactly is dropped, with a note (:attr:`GridSpec.dropped`,
:func:`dropped_note`): two trials are the same run when their *effective* configs are equal
(:func:`effective_config`), e.g. Central at participation 0.6 and 1.0 (it trains one pooled client:
both sample 1 of 1 per round). Local at 0.6 is not dropped: it trains only the sampled clients.

A grid file must be a mapping with a non-empty ``grid:``; its ``name`` (default: the file
name) and every trial's name are safe path components (:data:`SAFE_NAME`), since the Tune
state directory and the MLflow run names are made from them.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping


from fedrsu.config import ConfigError, ExperimentConfig, apply_overrides, config_from_dict, load_yaml, parse_override
from fedrsu.common.configtools import deep_merge, flatten, from_dict, set_dotted
from fedrsu.fl.participation import clients_per_round
from fedrsu.fl.privacy import check_algorithm
from fedrsu.common.yaml_files import load_yaml_text
from fedrsu.runs.search import SearchSpec, check_axis_values, load_search

if TYPE_CHECKING:
    from fedrsu.fl.algorithm import Algorithm

GRID_KEYS = {"name", "description", "experiment", "preset", "base", "grid", "exclude", "tags", "search", "then"}
REQUIRED_GRID_KEYS = ("grid",)
PRESET_KEYS = {"description", "config"}
PRESET_DIR = "presets"
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._+=,-]*")  # no '/', no leading '.', no spaces or NUL
SAFE_CHARS = "letters, digits and . _ + = , - (not first: . + = , -; no '..')"
MAX_GRID_NAME, MAX_TRIAL_NAME = 64, 150
DEFAULT_MAX_TRIALS = 10_000  # fedrsu.sweep --max-trials: a grid that would expand to more is refused unexpanded


@dataclass(frozen=True)
class Trial:
    index: int
    name: str
    axes: dict[str, Any]  # the grid values of this trial
    config: ExperimentConfig


@dataclass(frozen=True)
class DroppedTrial:
    """A grid point that repeats an earlier trial exactly (:func:`effective_config`), so it is not run."""

    name: str
    axes: dict[str, Any]
    twin: str  # the name of the earlier trial it repeats
    why: str  # what makes the differing axis values the same run


@dataclass(frozen=True)
class Preset:
    name: str
    path: str
    config: dict[str, Any]
    description: str = ""
    source: str = field(default="", repr=False, compare=False)  # the preset file's text (what a sweep's record keeps)


@dataclass(frozen=True)
class GridSpec:
    name: str
    experiment: str
    base: dict[str, Any]  # preset config + grid base + overrides, merged
    axes: dict[str, list[Any]]
    description: str = ""
    tags: dict[str, str] = field(default_factory=dict)
    path: str = ""
    preset: Preset | None = None
    exclude: tuple[dict[str, Any], ...] = ()
    overrides: tuple[str, ...] = ()
    search: SearchSpec | None = None  # the grid's search: section (fedrsu.runs.search): each point searched
    expanded: tuple[Trial, ...] = field(default=(), repr=False, compare=False)  # set by load_grid
    dropped: tuple[DroppedTrial, ...] = field(default=(), repr=False, compare=False)  # set by load_grid
    source: str = field(default="", repr=False, compare=False)  # the grid file's text (what a sweep's record keeps)

    def trials(self) -> list[Trial]:
        """The validated trials; :func:`load_grid` expands and validates them once."""
        return list(self.expanded) if self.expanded else expand(self)

    def dropped_note(self) -> str | None:
        """One line naming the grid points dropped as repeats (None when there are none)."""
        if not self.dropped:
            return None
        n = len(self.dropped)
        items = "; ".join(f"{d.name} runs as {d.twin} ({d.why})" for d in self.dropped)
        return f"note: dropped {n} trial{'s' if n > 1 else ''} that repeat{'s' if n == 1 else ''} another exactly: {items}"


def unsafe_name(name: str, limit: int) -> str | None:
    """Why ``name`` is not a safe path component (None when it is)."""
    if not name:
        return "it is empty"
    if len(name) > limit:
        return f"it has {len(name)} characters (at most {limit})"
    if not SAFE_NAME.fullmatch(name) or ".." in name:
        return f"it may hold only {SAFE_CHARS}"
    return None


def _located(exc: ConfigError, where: str) -> ConfigError:
    """``exc`` with where its value came from appended, its key kept."""
    err = ConfigError("", f"{exc} ({where})")
    err.key = exc.key
    return err


def check_partial(data: Mapping[str, Any], where: str) -> None:
    """Check the keys present in a partial config (names, types, ranges); ``where`` goes into the error."""
    try:
        from_dict(ExperimentConfig, data, build=False)
    except ConfigError as exc:
        raise _located(exc, where) from exc


def _dotted(key: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    set_dotted(out, key, value)
    return out


def preset_path(name: str, grid_dir: str | Path) -> Path:
    """``laptop`` -> ``<grid_dir>/presets/laptop.yaml``; a path ending in .yaml is taken as is."""
    if name.endswith((".yaml", ".yml")):
        return Path(name)
    return Path(grid_dir) / PRESET_DIR / f"{name}.yaml"


def available_presets(grid_dir: str | Path) -> list[str]:
    return sorted(p.stem for p in (Path(grid_dir) / PRESET_DIR).glob("*.yaml"))


def load_preset(name: str, grid_dir: str | Path) -> Preset:
    path = preset_path(name, grid_dir)
    if not path.exists():
        known = ", ".join(available_presets(grid_dir)) or "none"
        raise ConfigError("preset", f"unknown preset '{name}' (no file {path}); known presets: {known}")
    data = load_yaml(path, "preset file")
    return preset_from_data(data, path, path.read_text())


def preset_from_data(data: Mapping[str, Any], path: str | Path, source: str = "") -> Preset:
    """A preset from its file's parsed YAML (``source``: the file's text); ``path`` names it in errors."""
    path = Path(path)
    unknown = set(data) - PRESET_KEYS
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown preset key in {path}; known: {', '.join(sorted(PRESET_KEYS))}")
    cfg = data.get("config") or {}
    if not isinstance(cfg, Mapping):
        raise ConfigError("config", f"{path}: must be a mapping of config sections")
    check_partial(cfg, f"in preset {path}")
    return Preset(name=path.stem, path=str(path), config=dict(cfg), description=str(data.get("description") or ""),
                  source=source)


def _check_preset_overlap(preset: Preset, base: Mapping[str, Any], path: Path) -> None:
    owned = set(flatten(preset.config))
    for key in flatten(base):
        if key in owned or any(o.startswith(key + ".") for o in owned):
            raise ConfigError(f"base.{key}", f"{path}: also set by preset '{preset.name}' ({preset.path}); the preset owns "
                                             "the scale settings: remove it from the grid's base, make it an axis, or use --set")


def _load_axes(data: Mapping[str, Any], path: Path, max_trials: int | None, replaced: set[str]) -> dict[str, list[Any]]:
    """The grid's axes, counted (``replaced``: axes a ``--set`` pins to one value) before each value is checked."""
    axes = data.get("grid") or {}
    if not isinstance(axes, Mapping):
        raise ConfigError("grid", f"{path}: must map config keys to lists of values")
    axes = {str(k): (list(v) if isinstance(v, (list, tuple)) else [v]) for k, v in axes.items()}
    if not axes:
        raise ConfigError("grid", f"{path}: needs at least one axis (dotted config key -> list of values), "
                                  "e.g. 'grid: {seed: [0]}' for a single run")
    check_trial_count({k: v[:1] if k in replaced else v for k, v in axes.items()}, None, max_trials, path)
    for k, v in axes.items():
        if not v:
            raise ConfigError(f"grid.{k}", f"{path}: axis has no values")
        if len({json.dumps(x, sort_keys=True, default=str) for x in v}) != len(v):
            raise ConfigError(f"grid.{k}", f"{path}: axis lists a value twice: {v}")
        for x in v:
            check_partial(_dotted(k, x), f"grid axis '{k}' in {path}")
    return axes


def _load_header(data: Mapping[str, Any], path: Path) -> tuple[str, str, dict[str, str]]:
    """The grid's ``name``, ``experiment`` and ``tags``, checked."""
    if not data:
        raise ConfigError("", f"{path}: empty grid file; a grid maps 'name', 'preset', 'base' and 'grid' "
                              "(axes: dotted config key -> list of values), e.g. sweeps/smoke.yaml")
    unknown = set(data) - GRID_KEYS
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown grid key in {path}; known: {', '.join(sorted(GRID_KEYS))}")
    for key in REQUIRED_GRID_KEYS:
        if key not in data:
            raise ConfigError(key, f"{path}: required grid key is missing (the axes: dotted config key -> list of values)")
    for key in ("name", "experiment", "preset", "description"):
        if key in data and data[key] is not None and not isinstance(data[key], str):
            raise ConfigError(key, f"{path}: must be a string, got {data[key]!r}")
    tags = data.get("tags") or {}
    if not isinstance(tags, Mapping) or any(isinstance(v, (Mapping, list)) for v in tags.values()):
        raise ConfigError("tags", f"{path}: must map tag names to strings")
    name = data.get("name") or path.stem
    why = unsafe_name(name, MAX_GRID_NAME)
    if why:
        origin = "" if data.get("name") else " (the grid has no 'name:', so its file name is used)"
        raise ConfigError("name", f"{path}: {name!r} is not a safe directory name: {why}{origin}")
    return name, str(data.get("experiment") or f"fedrsu-{name}"), {str(k): str(v) for k, v in tags.items()}


def _load_exclude(data: Mapping[str, Any], axes: Mapping[str, list[Any]], path: Path) -> tuple[dict[str, Any], ...]:
    entries = data.get("exclude") or []
    if not isinstance(entries, list):
        raise ConfigError("exclude", f"{path}: must be a list of {{axis: value}} mappings")
    out = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, Mapping) or not entry:
            raise ConfigError(f"exclude[{i}]", f"{path}: must be a non-empty mapping of grid axes to values")
        check_axis_values(entry, axes, f"exclude[{i}]", str(path))
        out.append(dict(entry))
    return tuple(out)


def check_trial_count(axes: Mapping[str, list[Any]], search: SearchSpec | None, max_trials: int | None,
                      path: Path) -> None:
    """The grid's trials (the product of its axis lengths, times a search's trials per point) are at most
    ``max_trials``; counted before anything is expanded, so a grid of a million points fails at once."""
    points = math.prod(len(v) for v in axes.values())
    total = points * (search.most_trials_per_point() if search is not None else 1)
    if max_trials is None or total <= max_trials:
        return
    sizes = " x ".join(f"{k} {len(v)}" for k, v in axes.items())
    searched = f", times up to {search.most_trials_per_point():,} searched trials per point" if search else ""
    raise ConfigError("grid", f"{path}: expands to {total:,} trials ({sizes}{searched}), more than --max-trials "
                              f"{max_trials:,}; use fewer axis values, split the grid, or raise --max-trials")


def grid_name(path: str | Path) -> str:
    """The name of the grid in ``path`` (its ``name:``, else its file name), read from its header only."""
    return _load_header(load_yaml(path, "grid file"), Path(path))[0]


def load_grid(path: str | Path, overrides: list[str] | tuple[str, ...] = (), preset: str | Preset | None = None,
              max_trials: int | None = DEFAULT_MAX_TRIALS, source: str | None = None) -> GridSpec:
    """Read a grid file; ``preset`` (a name, a .yaml path or a loaded :class:`Preset`) replaces the grid's
    ``preset:``; ``overrides`` (``key=value``) apply to every trial. An override whose key is a grid axis
    replaces that axis with the single value. A grid of more than ``max_trials`` trials (None: no limit) is
    refused before it is expanded. ``source``: the grid's text to use instead of the file's (a resumed sweep's
    record); ``path`` then only names it and locates presets given by name.
    """
    path = Path(path)
    if source is None:
        data = load_yaml(path, "grid file")
        source = path.read_text()
    else:
        data = load_yaml_text(source, f"{path} (as the sweep's record keeps it)") or {}
        if not isinstance(data, Mapping):
            raise ConfigError("", f"{path} (as the sweep's record keeps it): top level must be a mapping")
    name, experiment, tags = _load_header(data, path)
    axes = _load_axes(data, path, max_trials, {parse_override(text)[0] for text in overrides})
    exclude = _load_exclude(data, axes, path)
    base = data.get("base") or {}
    if not isinstance(base, Mapping):
        raise ConfigError("base", f"{path}: must be a mapping of config sections")
    check_partial(base, f"in the base of {path}")
    preset_name = preset or data.get("preset")
    spec_preset = None
    if preset_name:
        spec_preset = preset_name if isinstance(preset_name, Preset) else load_preset(str(preset_name), path.parent)
        _check_preset_overlap(spec_preset, base, path)
        base = deep_merge(spec_preset.config, base)
    base_over = []
    for text in overrides:
        key, value = parse_override(text)
        check_partial(_dotted(key, value), f"--set {text}")
        if key in axes:
            axes[key] = [value]
        else:
            base_over.append(text)
    base = apply_overrides(base, base_over)
    if data.get("then") is not None and data.get("search") is None:
        raise ConfigError("then", f"{path}: reruns a search's best configurations: it needs a search: section")
    search = load_search(data["search"], axes, data.get("then"), str(path)) if data.get("search") is not None else None
    check_trial_count(axes, search, max_trials, path)
    spec = GridSpec(name=name, experiment=experiment, base=base, axes=axes,
                    description=str(data.get("description") or ""), tags=tags, path=str(path), preset=spec_preset,
                    exclude=exclude, overrides=tuple(overrides), search=search, source=source)
    dropped: list[DroppedTrial] = []
    trials = expand(spec, dropped)  # validate every trial now, once
    if not trials:
        raise ConfigError("exclude", f"{path}: every trial of the grid is excluded")
    if search is not None:
        check_search(search, trials, path)
    return dataclasses.replace(spec, expanded=tuple(trials), dropped=tuple(dropped))


def check_search(search: SearchSpec, trials: list[Trial], path: Path) -> None:
    """Every trial of a searched grid has a validation split, and every value each dimension that applies to it
    can take is a valid config value there (the ends of a range, every choice)."""
    for t in trials:
        if t.config.data.val_share <= 0:
            raise ConfigError("data.val_share", f"{path}: trial {t.name}: search.metric '{search.metric}' is read on "
                              "each seen client's validation split: set data.val_share (e.g. 0.2) in the base")
        for d in search.dims_for(t.axes):
            for value in d.sample_values():
                try:
                    t.config.with_overrides({d.key: value})
                except ConfigError as exc:
                    raise ConfigError(f"search.space.{d.key}", f"{path}: trial {t.name}: the value {value!r} does not "
                                      f"fit: {exc}") from exc


def trial_config(base: Mapping[str, Any], axes: Mapping[str, Any]) -> ExperimentConfig:
    data = deep_merge(base, {})
    for k, v in axes.items():
        set_dotted(data, k, v)
    return config_from_dict(data)


@functools.lru_cache(maxsize=16)
def _check_trace(path: str) -> None:
    """``fl.stragglers.trace``'s file reads as a trace (once per file for a grid's trials)."""
    from fedrsu.fl.traces import TraceError, read_trace

    try:
        read_trace(path)
    except TraceError as exc:
        raise ConfigError("fl.stragglers.trace", str(exc)) from exc


def check_names(cfg: ExperimentConfig) -> Algorithm:
    """Registry lookups a config implies: algorithm and its hyperparameters, codec chains, backbone and preset; returns
    the algorithm."""
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.asynchronous import check_async
    from fedrsu.fl.compression.transport import check_compression
    from fedrsu.sceneflow.backbones import backbone_spec

    algorithm = build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
    check_algorithm(cfg.fl.privacy, cfg.fl.algorithm, algorithm.averages_uploads)
    check_async(cfg.fl.mode, cfg.fl.algorithm, algorithm)
    check_compression(cfg.fl.compression, algorithm)
    if cfg.fl.stragglers.trace not in (None, "rsu"):
        _check_trace(cfg.fl.stragglers.trace)
    spec = backbone_spec(cfg.model.backbone)
    if cfg.model.preset not in spec.presets:
        raise ConfigError("model.preset", f"backbone '{spec.name}' has no preset '{cfg.model.preset}'; presets: {', '.join(spec.presets)}")
    return algorithm


def effective_config(cfg: ExperimentConfig, algorithm: Algorithm) -> tuple[str, dict[str, str]]:
    """The config as the run sees it (a canonical JSON text): equal for two trials iff they are the same run. It
    is the whole config except ``fl.participation``, which enters the round loop only as the number of clients
    sampled per round (``fedrsu.fl.participation.clients_per_round`` of the training population: Central's one
    pooled client is sampled at any fraction). Second: what was normalised, for the note."""
    from fedrsu.fl.plan import plan_clients

    data = cfg.to_dict()
    population = len(plan_clients(cfg, algorithm).population)
    k = clients_per_round(population, cfg.fl.participation)
    data["fl"]["participation"] = {"clients_per_round": k, "population": population}
    why = {"fl.participation": f"sample {k} of {population} client{'s' if population > 1 else ''} per round"}
    return json.dumps(data, sort_keys=True, default=str), why


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, Mapping):
        return ",".join(f"{k}={_short(x)}" for k, x in v.items()) or "none"
    if isinstance(v, (list, tuple)):
        return "+".join(_short(x) for x in v) or "none"
    return str(v).replace("/", "-").replace(":", "-")  # codec specs: topk:0.1 -> topk-0.1


def _excluded(axes: Mapping[str, Any], exclude: tuple[dict[str, Any], ...]) -> bool:
    return any(all(axes.get(k) == v for k, v in entry.items()) for entry in exclude)


def expand(spec: GridSpec, dropped: list[DroppedTrial] | None = None) -> list[Trial]:
    """The grid's trials, each validated; a point that repeats an earlier trial exactly (:func:`effective_config`)
    is left out and appended to ``dropped``."""
    keys = list(spec.axes)
    trials = []
    seen: dict[str, Trial] = {}
    by_name: dict[str, Trial] = {}
    for values in itertools.product(*(spec.axes[k] for k in keys)):
        axes = dict(zip(keys, values))
        if _excluded(axes, spec.exclude):
            continue
        i = len(trials)
        try:
            cfg = trial_config(spec.base, axes)
            algorithm = check_names(cfg)
        except ConfigError as exc:
            where = ", ".join(f"{k}={v!r}" for k, v in axes.items())
            err = ConfigError("", f"grid '{spec.name}' trial {i} ({where}): {exc}")
            err.key = exc.key
            raise err from exc
        name = _trial_name(spec, axes)
        twin = by_name.get(name)
        if twin is not None:
            raise ConfigError("grid", f"{spec.path}: trials {twin.index} and {i} are both named {name!r}; "
                                      "make the axis values differ in their short form (1 and 1.0 read alike)")
        effective, why = effective_config(cfg, algorithm)
        twin = seen.get(effective)
        if twin is not None:
            if dropped is not None:
                same = [f"{k.split('.')[-1]} {_short(axes[k])} and {_short(twin.axes[k])} both "
                        f"{why.get(k, 'give the same config')}" for k in keys if axes[k] != twin.axes[k]]
                dropped.append(DroppedTrial(name, axes, twin.name, "; ".join(same)))
            continue
        trial = Trial(index=i, name=name, axes=axes, config=cfg)
        seen[effective] = by_name[name] = trial
        trials.append(trial)
    return trials


def _trial_name(spec: GridSpec, axes: Mapping[str, Any]) -> str:
    """``algorithm=fedavg_seed=0``: a safe path component, or an error naming the axis."""
    parts = []
    for k, v in axes.items():
        part = f"{k.split('.')[-1]}={_short(v)}"
        why = unsafe_name(part, MAX_TRIAL_NAME)
        if why:
            raise ConfigError(f"grid.{k}", f"{spec.path}: value {v!r} makes the trial name part {part!r}, "
                                           f"not a safe path component: {why}")
        parts.append(part)
    name = "_".join(parts) or "base"
    if len(name) > MAX_TRIAL_NAME:
        raise ConfigError("grid", f"{spec.path}: trial name {name[:40]!r}... has {len(name)} characters "
                                  f"(at most {MAX_TRIAL_NAME}); use fewer or shorter axes")
    return name


def fingerprint(trials: list[Trial]) -> str:
    """A hash of every trial's name and full config: equal iff the grid expands to the same runs."""
    blob = json.dumps([[t.name, t.config.to_dict()] for t in trials], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
