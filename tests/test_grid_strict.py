"""Every YAML file the tools read is strict and bounded (fedrsu.common.yaml_files): a repeated key is an error
naming the key and both lines, aliases are refused, a file must be a regular file of at most 1 MiB, and a grid
that would expand past ``--max-trials`` is refused before it is expanded. Real files, and the real CLI in a
fresh process where the exit status matters."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fedrsu.common.yaml_files import MAX_YAML_BYTES
from fedrsu.config import ConfigError, load_config, parse_override
from fedrsu.runs.grid import load_grid

from conftest import tiny_config_dict

REPO = Path(__file__).resolve().parents[1]
BASE = yaml.safe_dump({"base": tiny_config_dict()}, sort_keys=False)


def _sweep(*argv: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "fedrsu.sweep", *argv], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def _one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def _error(path: Path, *args) -> ConfigError:
    with pytest.raises(ConfigError) as exc:
        load_grid(path, *args)
    return exc.value


# the probe's grids: each runs something else than it says, with PyYAML's last-one-wins
REPEATS = {
    "base": ("name: rep\nbase:\n  fl: {algorithm: local}\n  data: {num_points: 64}\n  fl: {participation: 0.5}\n"
             "grid:\n  seed: [0]\n", "fl", 3, 5),
    "axis": ("name: rep\ngrid:\n  fl.algorithm: [fedavg, local]\n  seed: [0]\n  fl.algorithm: [central]\n", "fl.algorithm", 3, 5),
    "name": ("name: first\ngrid:\n  seed: [0]\nname: second\n", "name", 1, 4),
    "flow": ("name: rep\ngrid: {seed: [0], seed: [1]}\n", "seed", 2, 2),
}


@pytest.mark.parametrize("case", sorted(REPEATS))
def test_a_repeated_key_is_refused_naming_the_key_and_both_lines(tmp_path, case):
    text, key, first, again = REPEATS[case]
    path = tmp_path / "g.yaml"
    path.write_text(text)  # refused while it is parsed: nothing else of the file matters
    err = _error(path)
    assert err.key == key
    assert str(err) == (f"{path} line {again}: key {key!r} is repeated (first at line {first}, again at line {again}); "
                        "YAML would keep only the last: write each key once (merge the two entries)")


def test_the_probe_grid_with_two_fl_sections_stops_the_dry_run_and_the_run(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text(REPEATS["base"][0])
    for extra in (["--dry-run"], ["--project-dir", str(tmp_path)]):
        line = _one_error_line(_sweep("--grid", str(path), *extra))
        assert line == (f"error: {path} line 5: key 'fl' is repeated (first at line 3, again at line 5); YAML would keep "
                        "only the last: write each key once (merge the two entries)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.yaml"]  # no mlflow.db, no ray_results


def test_presets_configs_and_set_values_are_strict_too(tmp_path):
    (tmp_path / "presets").mkdir()
    (tmp_path / "presets" / "p.yaml").write_text("config:\n  fl: {rounds: 2}\n  fl: {rounds: 3}\n")
    grid = tmp_path / "g.yaml"
    grid.write_text("name: g\npreset: p\ngrid: {seed: [0]}\n")
    err = _error(grid)
    assert err.key == "fl" and str(err).startswith(f"{tmp_path / 'presets' / 'p.yaml'} line 3: key 'fl' is repeated")
    config = tmp_path / "config.yaml"
    config.write_text("seed: 1\nfl: {rounds: 2}\nseed: 2\n")
    with pytest.raises(ConfigError, match=r"line 3: key 'seed' is repeated \(first at line 1, again at line 3\)"):
        load_config(config)
    with pytest.raises(ConfigError, match=r"--set 'fl=\{rounds: 2, rounds: 3\}' is not valid YAML .*key 'rounds' is repeated"):
        parse_override("fl={rounds: 2, rounds: 3}")
    assert parse_override("fl={rounds: 2, mode: sync}") == ("fl", {"rounds": 2, "mode": "sync"})


def test_aliases_are_refused_so_no_file_expands_beyond_what_it_holds(tmp_path):
    laughs = ["name: lol", "a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    laughs += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]  # 9^9 strings once expanded
    path = tmp_path / "g.yaml"
    path.write_text("\n".join(laughs + ["grid: {seed: [0]}"]) + "\n")
    assert path.stat().st_size < 1000
    err = _error(path)
    assert str(err).startswith(f"{path} line 3: invalid YAML: alias '*a0': fedrsu's YAML files take no aliases")
    anchored = tmp_path / "anchor.yaml"  # an anchor nobody refers to is harmless
    anchored.write_text("name: anchored\n" + BASE + "grid: {seed: &s [0]}\n")
    assert [t.axes for t in load_grid(anchored).trials()] == [{"seed": 0}]


def test_a_grid_file_must_be_a_regular_file_of_bounded_size(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # opening it would block until a writer came
    big = tmp_path / "big.yaml"
    big.write_text("name: big\n" + BASE + "grid: {seed: [0]}\n" + "#" * MAX_YAML_BYTES + "\n")
    cases = {tmp_path: "is a directory; give a .yaml file", Path("/dev/zero"): "is a device, not a regular file",
             fifo: "is a fifo, not a regular file",
             big: f"has {big.stat().st_size:,} bytes, more than the {MAX_YAML_BYTES:,} a grid file may hold"}
    for path, why in cases.items():
        assert str(_error(path)) == f"grid file {path} {why}" + ("; give a .yaml file" if "regular" in why else "")
    for path in (tmp_path, Path("/dev/zero"), fifo):
        assert _one_error_line(_sweep("--grid", str(path), "--dry-run")).startswith(f"error: grid file {path} is a")
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"name: \xff\xfe\n")
    assert "not UTF-8 text" in str(_error(binary))


def _product_grid(tmp_path: Path, sizes: dict[str, int]) -> Path:
    path = tmp_path / "grid.yaml"
    axes = "".join(f"  {k}: [{', '.join(str(i) for i in range(n))}]\n" for k, n in sizes.items())
    path.write_text("name: big\n" + BASE + "grid:\n" + axes)
    return path


def test_a_grid_past_the_trial_limit_is_refused_before_it_is_expanded(tmp_path):
    # a billion grid points: expanding (or even checking each value of) it would never end
    huge = _product_grid(tmp_path, {"seed": 1000, "data.seed": 1000, "train.seed": 1000})
    err = _error(huge)
    assert err.key == "grid" and str(err) == (
        f"config key 'grid': {huge}: expands to 1,000,000,000 trials (seed 1000 x data.seed 1000 x train.seed 1000), "
        "more than --max-trials 10,000; use fewer axis values, split the grid, or raise --max-trials")
    line = _one_error_line(_sweep("--grid", str(huge), "--dry-run"))
    assert "expands to 1,000,000,000 trials" in line
    small = _product_grid(tmp_path, {"seed": 3, "data.seed": 2})
    assert "expands to 6 trials (seed 3 x data.seed 2), more than --max-trials 5" in str(_error(small, (), None, 5))
    assert len(load_grid(small, (), None, 6).trials()) == 6
    assert len(load_grid(small, ["seed=0"], None, 2).trials()) == 2  # --set pins an axis before it is counted
    assert "--max-trials 5" in _one_error_line(_sweep("--grid", str(small), "--dry-run", "--max-trials", "5"))
    ok = _sweep("--grid", str(small), "--dry-run", "--max-trials", "6")
    assert ok.returncode == 0 and ok.stdout.count("seed=") >= 6, ok.stderr
