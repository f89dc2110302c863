"""What ``--resume`` rebuilds a sweep from: the grid and the preset its record keeps by content.

A sweep's record (``fedrsu_sweep.json``, :class:`actors.sweep_driver.SweepState`) holds the grid
file's text and the resolved preset file's text, so a resume needs neither where the preset lived
(``preset: ../scales/tiny.yaml`` resolved from the first run's working directory, or
``presets/NAME.yaml`` beside the grid) nor the working directory it was started from.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from fedrsu.common.yaml_files import load_yaml_text
from fedrsu.config import ConfigError
from fedrsu.runs.grid import GridSpec, Preset, grid_name, load_grid, preset_from_data


def recorded_preset(state: Any) -> Preset | None:
    """The preset the sweep started with, rebuilt from its record (None: no preset, or a record too old to hold it)."""
    if state.preset_source is None:
        return None
    return preset_from_data(load_yaml_text(state.preset_source, f"{state.preset_path} (as the sweep's record keeps it)") or {},
                            state.preset_path, state.preset_source)


def check_same_grid(grid_path: str | Path, state: Any, exp_dir: Any) -> None:
    """Refuse to resume the sweep in ``exp_dir`` with a grid other than the one it ran, naming both."""
    name = grid_name(grid_path)
    if name != state.grid_name:
        raise ConfigError("--resume", f"{exp_dir} is a sweep of grid '{state.grid_name}' ({state.grid_path}), not of "
                                      f"grid '{name}' ({grid_path}); resume it with --grid {state.grid_path} --resume "
                                      f"{exp_dir}, or run grid '{name}' without --resume")


def recorded_grid(grid_path: str | Path, state: Any, overrides: list[str] | None, preset: str | None,
                  max_trials: int | None) -> GridSpec:
    """The resumed sweep's grid: the recorded grid text with the recorded preset (by content) and overrides,
    or the ``overrides`` / ``preset`` given now (a preset named now resolves beside ``grid_path`` as usual)."""
    overrides = state.overrides if overrides is None else overrides
    if state.grid_source is None:  # a record written before records kept the grid's text
        return load_grid(grid_path, overrides, preset or state.preset, max_trials)
    return load_grid(grid_path, overrides, preset or recorded_preset(state), max_trials, source=state.grid_source)


def edited_grid(grid_path: str | Path, state: Any, overrides: list[str] | None, preset: str | None,
                max_trials: int | None) -> GridSpec | None:
    """The grid file as it is now, when its text differs from the record's (None: unchanged)."""
    if state.grid_source is None or Path(grid_path).read_text() == state.grid_source:
        return None
    return load_grid(grid_path, state.overrides if overrides is None else overrides, preset or recorded_preset(state),
                     max_trials)
