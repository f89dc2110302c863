"""A sweep's record (``fedrsu_sweep.json``) rebuilds the sweep on ``--resume`` by content: from another working
directory, with its preset file gone (a preset named beside the grid, or given by its path), by either way in
(the grid's latest sweep, the sweep's directory). Real records written by the sweep's own start (MLflow on SQLite);
nothing starts Ray. The interrupted-and-resumed sweep itself: tests/test_resume.py."""
import pytest
import yaml

from fedrsu.config import ConfigError

from conftest import tiny_config_dict


def write_grid(root, preset: str):
    """A grid whose scale is a preset: ``named``: presets/tiny.yaml beside the grid; ``path``: a file elsewhere."""
    base = tiny_config_dict()
    del base["fl"], base["runtime"]
    preset_file = root / ("presets/tiny.yaml" if preset == "named" else "scales/tiny.yaml")
    preset_file.parent.mkdir()
    preset_file.write_text(yaml.safe_dump({"config": {"fl": {"rounds": 3}}}))
    grid = root / "grid.yaml"
    grid.write_text(yaml.safe_dump({"name": "rec", "experiment": "fedrsu-rec", "base": base,
                                    "preset": "tiny" if preset == "named" else str(preset_file),
                                    "grid": {"fl.algorithm": ["fedavg", "local"]}}))
    return grid, preset_file


def start_sweep(grid, project):
    """What a sweep writes before its first trial: its directory, its parent run and its record."""
    from actors.startup_checks import claim_sweep_dir
    from actors.sweep_driver import SweepOptions, open_parent_run, resolve_sweep

    opts = SweepOptions(grid, project_dir=project)
    sweep = resolve_sweep(opts)
    sweep.name = claim_sweep_dir(sweep.storage, "rec-1")
    return open_parent_run(sweep, ([2.0], [0.0], [8e9]), opts), project / "ray_results" / sweep.name


@pytest.mark.parametrize("preset", ["named", "path"])
def test_resume_rebuilds_the_sweep_from_its_record_wherever_it_runs(tmp_path, monkeypatch, preset):
    from actors.sweep_driver import SweepOptions, resolve_sweep

    grid, preset_file = write_grid(tmp_path, preset)
    state, sweep_dir = start_sweep(grid, tmp_path)
    preset_file.unlink()  # the record holds it
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    for way_in in (True, str(sweep_dir)):
        found = resolve_sweep(SweepOptions(grid, project_dir=tmp_path, resume=way_in))
        assert found.state.parent_run_id == state.parent_run_id and found.exp_dir.path == str(sweep_dir)
        assert found.grid.preset.config == {"fl": {"rounds": 3}} and [t.config.fl.rounds for t in found.grid.trials()] == [3, 3]
    with pytest.raises(ConfigError, match="no longer expands"):  # new overrides must still give the same trials
        resolve_sweep(SweepOptions(grid, overrides=["fl.rounds=7"], project_dir=tmp_path, resume=str(sweep_dir)))
    grid.write_text(grid.read_text().replace("- local", "- central"))  # an edited grid is not silently resumed
    with pytest.raises(ConfigError, match="no longer expands"):
        resolve_sweep(SweepOptions(grid, project_dir=tmp_path, resume=str(sweep_dir)))
