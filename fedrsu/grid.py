"""Sweep grids: a YAML file naming a base config and axes whose cross product are trials.

```yaml
name: smoke
experiment: fedrsu-smoke        # MLflow experiment (default: fedrsu-<name>)
base:                           # ExperimentConfig overrides shared by every trial
  fl: {rounds: 3}
grid:                           # dotted config key -> values (full cross product)
  fl.algorithm: [fedavg, local, central]
  fl.participation: [1.0, 0.5]
```
Every trial's config is built and validated before anything starts, so a typo in a grid
fails in the driver with the key named, not hours later in a worker.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from fedrsu.config import ConfigError, ExperimentConfig, apply_overrides, config_from_dict, load_yaml, parse_override
from fedrsu.configtools import deep_merge, set_dotted

GRID_KEYS = {"name", "description", "experiment", "base", "grid", "tags"}


@dataclass(frozen=True)
class Trial:
    index: int
    name: str
    axes: dict[str, Any]  # the grid values of this trial
    config: ExperimentConfig


@dataclass(frozen=True)
class GridSpec:
    name: str
    experiment: str
    base: dict[str, Any]
    axes: dict[str, list[Any]]
    description: str = ""
    tags: dict[str, str] = field(default_factory=dict)
    path: str = ""

    def trials(self) -> list[Trial]:
        return expand(self)


def load_grid(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> GridSpec:
    """Read a grid file; ``overrides`` (``key=value``) apply to every trial's base config.

    An override whose key is a grid axis replaces that axis with the single value.
    """
    path = Path(path)
    data = load_yaml(path)
    unknown = set(data) - GRID_KEYS
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown grid key in {path}; known: {', '.join(sorted(GRID_KEYS))}")
    name = str(data.get("name") or path.stem)
    axes = data.get("grid") or {}
    if not isinstance(axes, Mapping):
        raise ConfigError("grid", f"{path}: must map config keys to lists of values")
    axes = {str(k): (list(v) if isinstance(v, (list, tuple)) else [v]) for k, v in axes.items()}
    for k, v in axes.items():
        if not v:
            raise ConfigError(f"grid.{k}", f"{path}: axis has no values")
    base = data.get("base") or {}
    if not isinstance(base, Mapping):
        raise ConfigError("base", f"{path}: must be a mapping of config sections")
    base_over = []
    for text in overrides:
        key, value = parse_override(text)
        if key in axes:
            axes[key] = [value]
        else:
            base_over.append(text)
    base = apply_overrides(base, base_over)
    tags = {str(k): str(v) for k, v in (data.get("tags") or {}).items()}
    spec = GridSpec(name=name, experiment=str(data.get("experiment") or f"fedrsu-{name}"), base=base, axes=axes,
                    description=str(data.get("description") or ""), tags=tags, path=str(path))
    expand(spec)  # validate every trial now
    return spec


def trial_config(base: Mapping[str, Any], axes: Mapping[str, Any]) -> ExperimentConfig:
    data = deep_merge(base, {})
    for k, v in axes.items():
        set_dotted(data, k, v)
    return config_from_dict(data)


def check_names(cfg: ExperimentConfig) -> None:
    """Registry lookups a config implies: algorithm and its hyperparameters, backbone and preset."""
    from fedrsu.algorithm import build_algorithm
    from fedrsu.backbones import backbone_spec

    build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
    spec = backbone_spec(cfg.model.backbone)
    if cfg.model.preset not in spec.presets:
        raise ConfigError("model.preset", f"backbone '{spec.name}' has no preset '{cfg.model.preset}'; presets: {', '.join(spec.presets)}")


def _short(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v).replace("/", "-")


def expand(spec: GridSpec) -> list[Trial]:
    keys = list(spec.axes)
    trials = []
    for i, values in enumerate(itertools.product(*(spec.axes[k] for k in keys))):
        axes = dict(zip(keys, values))
        try:
            cfg = trial_config(spec.base, axes)
            check_names(cfg)
        except ConfigError as exc:
            where = ", ".join(f"{k}={v!r}" for k, v in axes.items())
            err = ConfigError("", f"grid '{spec.name}' trial {i} ({where}): {exc}")
            err.key = exc.key
            raise err from exc
        name = "_".join(f"{k.split('.')[-1]}={_short(v)}" for k, v in axes.items()) or "base"
        trials.append(Trial(index=i, name=name, axes=axes, config=cfg))
    return trials
