"""Every numeric option of every command goes through the config's one range rule
(:mod:`fedrsu.common.cli_options` -> :func:`~fedrsu.common.configtools.check_number`): finite, inside its
interval, an integer where one is meant; a bad value is one ``error: option '--x': ...`` line and exit status 2,
before anything is read, started or written."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

import dashboards.predict as predict_cli
import dashboards.report as report_cli
import fedrsu.data.__main__ as data_cli
import fedrsu.sweep as sweep_cli
import fedrsu.traces as traces_cli

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "sweeps" / "smoke.yaml")
COMMANDS = {"fedrsu.sweep": sweep_cli, "fedrsu.data": data_cli, "fedrsu.traces": traces_cli,
            "dashboards.predict": predict_cli, "dashboards.report": report_cli}


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def _numeric_flags(parser: argparse.ArgumentParser) -> set[str]:
    """The options whose value is parsed into numbers: type int or float, or a list parser of this package."""
    flags = set()
    for p in _parsers(parser):
        for a in p._actions:
            if a.option_strings and a.type is not None and (a.type in (int, float) or getattr(a.type, "__module__", "")
                                                            .startswith(("fedrsu", "dashboards"))):
                flags.add(max(a.option_strings, key=len))
    return flags


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_numeric_option_is_in_its_commands_range_table(command):
    module = COMMANDS[command]
    table = getattr(module, "NUMERIC_OPTIONS", {})
    assert _numeric_flags(module.build_parser()) == set(table), command
    for interval, kind in table.values():
        assert kind in (int, float) and "inf" not in interval  # every option is bounded


SWEEP_BAD = [
    (["--progress-interval", "0"], "option '--progress-interval': must be a finite number in [1, 86400], got 0.0"),
    (["--progress-interval", "-5"], "option '--progress-interval': must be a finite number in [1, 86400], got -5.0"),
    (["--progress-interval", "nan"], "option '--progress-interval': must be a finite number in [1, 86400], got nan"),
    (["--cluster-cpus", "inf"], "option '--cluster-cpus': must be a finite number in (0, 100000], got inf"),
    (["--cluster-cpus", "16,nan"], "option '--cluster-cpus': must be a finite number in (0, 100000], got nan"),
    (["--cluster-cpus", "16,0"], "option '--cluster-cpus': must be a finite number in (0, 100000], got 0.0"),
    (["--cluster-cpus", "1e12"], "option '--cluster-cpus': must be a finite number in (0, 100000], got 1000000000000.0"),
    (["--cluster-cpus", "4", "--cluster-gpus", "-1"], "option '--cluster-gpus': must be a finite number in [0, 10000], got -1.0"),
    (["--num-cpus", "0"], "option '--num-cpus': must be an integer in [1, 100000], got 0"),
    (["--num-cpus", "-3"], "option '--num-cpus': must be an integer in [1, 100000], got -3"),
    (["--max-concurrent", "0"], "option '--max-concurrent': must be an integer in [1, 100000], got 0"),
    (["--max-failures", "-2"], "option '--max-failures': must be an integer in [-1, 1000], got -2"),
    (["--max-trials", "0"], "option '--max-trials': must be an integer in [1, 1000000], got 0"),
    (["--then-seeds", "0,99999999999"], "option '--then-seeds': must be an integer in [0, 4294967295], got 99999999999"),
]


@pytest.mark.parametrize("argv, message", SWEEP_BAD, ids=[" ".join(a) for a, _ in SWEEP_BAD])
def test_sweep_options_out_of_range_are_one_error_line(argv, message, capsys):
    assert sweep_cli.main(["--grid", SMOKE, "--dry-run", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"error: {message}\n" and captured.out == ""


def test_data_traces_and_predict_options_out_of_range(tmp_path, capsys):
    cases = [
        (data_cli.main, ["synth", "--workers", "0", "--out", str(tmp_path / "s")],
         "option '--workers': must be an integer in [1, 1024], got 0"),
        (data_cli.main, ["synth", "--seed", "-1", "--out", str(tmp_path / "s")],
         "option '--seed': must be an integer in [0, 4294967295], got -1"),
        (data_cli.main, ["convert", "--src", str(tmp_path), "--dst", str(tmp_path / "d"), "--alpha", "inf"],
         "option '--alpha': must be a finite number in (0, 1000], got inf"),
        (traces_cli.main, ["show", str(tmp_path / "t.csv"), "--limit", "0"],
         "option '--limit': must be an integer in [1, 1000000], got 0"),
        (predict_cli.main, ["m.npz", "p.npz", "--points", "0", "--out-dir", str(tmp_path / "o")],
         "option '--points': must be an integer in [1, 1000000], got 0"),
        (predict_cli.main, ["m.npz", "p.npz", "--row", "-1", "--out-dir", str(tmp_path / "o")],
         "option '--row': must be an integer in [0, 1e9], got -1"),
    ]
    for main, argv, message in cases:
        assert main(argv) == 2, argv
        assert capsys.readouterr().err == f"error: {message}\n", argv
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def test_the_probe_commands_in_a_fresh_process(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for argv, message in ((["--progress-interval", "nan"], SWEEP_BAD[2][1]), (["--num-cpus", "0"], SWEEP_BAD[8][1])):
        proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", SMOKE, "--dry-run", *argv], cwd=tmp_path,
                              env=env, capture_output=True, text=True, timeout=300)
        assert (proc.returncode, proc.stderr, proc.stdout) == (2, f"error: {message}\n", ""), proc.stderr
