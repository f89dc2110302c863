"""Every user-facing error of ``python -m fedrsu.data`` and ``python -m dashboards.report`` is one
``error: ...`` line with the place and the fix, exit status 2 for bad input, no traceback (unless
``--verbose``), and nothing written or lost; the report passes over sweeps that never started a trial
and says which sweep it shows. Built from real files: a real MLflow SQLite store (written with
MLflow's client API), a SQLite file of garbage bytes, a foreign SQLite database, a file where a
directory is expected, a read-only directory."""
from __future__ import annotations

import csv
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fedrsu.common import tracking_schema as S
from fedrsu.catalog import ALL_CLIENT_IDS
from fedrsu.common.cli_errors import UsageError, bad_input_message, run_cli

ROOT = Path(__file__).resolve().parents[1]
GARBAGE = bytes(range(256)) * 64  # 16 KiB that is no SQLite file


def one_error_line(err: str) -> str:
    """The single line of stderr, which must be an ``error:`` line without a traceback."""
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def started(ms: int) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ms / 1000))


# --------------------------------------------------------------------------- a real, small MLflow store
def _trial(client, exp_id: str, parent: str, name: str, start: int, metrics: dict[str, float], status: str) -> str:
    from mlflow.entities import Metric

    tags = {S.TAG_PARENT_RUN: parent, S.TAG_KIND: S.KIND_TRIAL, S.TAG_TRIAL: name, S.TAG_ALGORITHM: "fedavg",
            S.TAG_BACKBONE: "flownet3d", S.TAG_PARTICIPATION: "full", S.TAG_PARTICIPATION_FRACTION: "1", S.TAG_SEED: "0"}
    run = client.create_run(exp_id, start_time=start, tags=tags, run_name=name)
    if metrics:
        client.log_batch(run.info.run_id, metrics=[Metric(k, v, start + 1, 1) for k, v in metrics.items()])
    client.set_terminated(run.info.run_id, status, end_time=start + 2)
    return run.info.run_id


def _sweep(client, exp_id: str, name: str, start: int, status: str | None = "FINISHED") -> str:
    run = client.create_run(exp_id, start_time=start, run_name=name,
                            tags={S.TAG_KIND: S.KIND_SWEEP, S.TAG_GRID: "cli-grid", S.TAG_PRESET: "tiny"})
    if status is not None:
        client.set_terminated(run.info.run_id, status, end_time=start + 10)
    return run.info.run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Experiment ``cli-rep``: a finished sweep with two trials, then two later sweeps that never started
    a trial (one without children, left RUNNING as a failed start-up leaves it; one whose only trial
    failed before its first round). Experiment ``cli-empty``: only a sweep without children."""
    from mlflow.tracking import MlflowClient

    root = tmp_path_factory.mktemp("cli_store")
    uri = S.default_tracking_uri(root)
    client = MlflowClient(uri)
    exp = client.create_experiment("cli-rep", artifact_location=(root / "mlartifacts").as_uri())
    t0 = 1_700_000_000_000
    done = _sweep(client, exp, "sweep-done", t0)
    result = {S.ROUND: 1.0, S.TRAIN_LOSS: 0.5, S.SEEN_EPE3D: 0.25, S.UNSEEN_EPE3D: 0.3}
    trials = [_trial(client, exp, done, f"fedavg-{i}", t0 + 100 + i, result, "FINISHED") for i in range(2)]
    empty = _sweep(client, exp, "sweep-empty", t0 + 60_000, status=None)
    stuck = _sweep(client, exp, "sweep-stuck", t0 + 120_000, status="FAILED")
    _trial(client, exp, stuck, "fedavg-x", t0 + 120_100, {}, "FAILED")
    exp2 = client.create_experiment("cli-empty", artifact_location=(root / "mlartifacts2").as_uri())
    only_empty = _sweep(client, exp2, "sweep-never", t0 + 200_000, status=None)
    return {"uri": uri, "db": root / S.DEFAULT_STORE, "done": done, "empty": empty, "stuck": stuck,
            "trials": trials, "only_empty": only_empty, "t0": t0}


def report(*argv: str) -> int:
    from dashboards.report import main

    return main([*argv, "--no-flow", "--no-data-stats"])


def db_state(path: Path) -> tuple[bytes, int]:
    return path.read_bytes(), path.stat().st_mtime_ns


# --------------------------------------------------------------------------- report: which sweep it shows
def test_report_skips_later_sweeps_that_never_started_a_trial(store, tmp_path, capsys):
    before = db_state(store["db"])
    assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(tmp_path / "r")) == 0
    out = capsys.readouterr().out
    shown = (f"showing sweep {store['done']} (sweep-done, started {started(store['t0'])}) of experiment 'cli-rep'; "
             "skipped 2 later sweeps with no trials")
    assert f"note: {shown}" in out, out
    with (tmp_path / "r" / "runs.csv").open() as f:
        assert sorted(row["run_id"] for row in csv.DictReader(f)) == sorted(store["trials"])
    assert f"S{shown[1:]}." in (tmp_path / "r" / "report.md").read_text()  # the page says it too
    assert db_state(store["db"]) == before  # the report only reads the store


def test_report_shows_a_sweep_given_by_id_and_pools_only_sweeps_with_trials(store, tmp_path, capsys):
    assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(tmp_path / "a"),
                  "--sweep", "all") == 0
    out = capsys.readouterr().out
    assert (f"note: showing sweep {store['done']} (sweep-done, started {started(store['t0'])}) of experiment 'cli-rep'; "
            "skipped 2 sweeps with no trials") in out
    assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(tmp_path / "b"),
                  "--sweep", store["empty"], "--include-unfinished") == 0
    out = capsys.readouterr().out
    assert f"note: showing sweep {store['empty']} (sweep-empty, started {started(store['t0'] + 60_000)})" in out
    assert "skipped" not in out


def test_report_errors_for_missing_experiment_sweep_or_trials(store, tmp_path, capsys):
    uri = store["uri"]
    cases = [
        (["--experiment", "nope"],
         f"error: no MLflow experiment 'nope', --tracking-uri {uri} (give one of its experiments: "),
        (["--experiment", "cli-rep", "--sweep", "0123abcd"],
         "error: experiment 'cli-rep' has no sweep (parent run) 0123abcd, --sweep 0123abcd (give latest, all or one of: "),
        (["--experiment", "cli-empty"],
         f"error: experiment 'cli-empty' has no sweep that started a trial (1 sweep(s) without a logged round, the latest "
         f"sweep {store['only_empty']} (sweep-never, started {started(store['t0'] + 200_000)})), --tracking-uri {uri} "
         "(rerun the sweep, or pass --sweep RUN_ID to report one anyway)"),
    ]
    for argv, message in cases:
        out = tmp_path / "r"
        assert report(*argv, "--tracking-uri", uri, "--out", str(out)) == 2, argv
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(message), line
        assert not out.exists(), "nothing is written before the sweeps are found"


# --------------------------------------------------------------------------- report: stores that are none
def test_report_refuses_a_corrupt_sqlite_store(tmp_path, capsys):
    db = tmp_path / "mlflow.db"
    db.write_bytes(GARBAGE)
    uri = f"sqlite:///{db}"
    assert report("--experiment", "x", "--tracking-uri", uri, "--out", str(tmp_path / "r")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: the MLflow store cannot be opened as SQLite: it is corrupt or no SQLite file (file is not "
                    f"a database), --tracking-uri {uri} (give the store a sweep wrote, e.g. --tracking-uri "
                    "sqlite:///$PWD/mlflow.db)")
    assert db.read_bytes() == GARBAGE and not (tmp_path / "r").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mlflow.db"]


def test_report_refuses_a_sqlite_file_that_is_no_mlflow_store(tmp_path, capsys):
    db = tmp_path / "other.db"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE notes (id INTEGER PRIMARY KEY, text TEXT)")
        con.execute("INSERT INTO notes (text) VALUES ('keep me')")
    con.close()
    before = db.read_bytes()
    uri = f"sqlite:///{db}"
    assert report("--experiment", "x", "--tracking-uri", uri, "--out", str(tmp_path / "r")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: the SQLite file is not an MLflow store (tables: notes), --tracking-uri {uri} (give the "
                    "store a sweep wrote, e.g. --tracking-uri sqlite:///$PWD/mlflow.db)")
    assert db.read_bytes() == before, "MLflow did not add its tables to someone else's database"


def test_report_refuses_a_missing_store_without_creating_one(tmp_path, capsys):
    db = tmp_path / "nothing.db"
    uri = f"sqlite:///{db}"
    assert report("--experiment", "x", "--tracking-uri", uri, "--out", str(tmp_path / "r")) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: no MLflow store (the SQLite file does not exist), --tracking-uri {uri} (")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- --out where it cannot be
def test_report_out_is_a_file(store, tmp_path, capsys):
    target = tmp_path / "report.html"
    target.write_text("my old report\n")
    assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(target)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: output directory is an existing file, --out '{target}' (give a directory path (a missing "
                    "one is created) or move the file away)")
    assert target.read_text() == "my old report\n" and sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]


def test_data_synth_and_stats_out_is_a_file(tmp_path, capsys):
    from fedrsu.data.__main__ import main

    target = tmp_path / "shards"
    target.write_text("not a directory\n")
    assert main(["synth", "--profile", "smoke", "--clients", "ips300/PC1", "--out", str(target), "--workers", "1"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"error: output directory is an existing file, --out '{target}' (give a directory path (a missing "
                    "one is created) or move the file away)")
    assert main(["synth", "--out", str(target / "sub"), "--clients", "ips300/PC1"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"error: output directory cannot be created: '{target}' is a file, --out '{target / 'sub'}' (")
    assert main(["stats", "--shards", str(target)]) == 2
    assert one_error_line(capsys.readouterr().err) == (
        f"error: not a directory (it is a file), --shards '{target}' (give a shard root written by 'convert' or 'synth')")
    assert target.read_text() == "not a directory\n" and sorted(p.name for p in tmp_path.iterdir()) == ["shards"]


def test_data_convert_dst_is_a_file(tmp_path, capsys):
    from fedrsu.data.__main__ import main

    (tmp_path / "src").mkdir()
    target = tmp_path / "dst"
    target.write_text("keep\n")
    assert main(["convert", "--src", str(tmp_path / "src"), "--dst", str(target), "--quiet"]) == 2
    assert one_error_line(capsys.readouterr().err).startswith(f"error: --dst '{target}' exists and is not a directory")
    assert target.read_text() == "keep\n"


def test_read_only_parent_directory(store, tmp_path, capsys):
    from fedrsu.data.__main__ import main

    locked = tmp_path / "locked"
    locked.mkdir()
    os.chmod(locked, 0o555)
    try:
        if os.geteuid() == 0 and os.access(locked, os.W_OK):  # root with CAP_DAC_OVERRIDE ignores permissions
            pytest.skip("running as root, which ignores file permissions")
        assert main(["synth", "--profile", "smoke", "--clients", "ips300/PC1", "--out", str(locked / "s")]) == 2
        assert one_error_line(capsys.readouterr().err) == (
            f"error: output directory cannot be created: '{locked}' is not writable, --out '{locked / 's'}' (fix its "
            "permissions or give a directory you can write)")
        assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(locked / "r")) == 2
        assert one_error_line(capsys.readouterr().err).startswith(
            f"error: output directory cannot be created: '{locked}' is not writable, --out '{locked / 'r'}' (")
        assert report("--experiment", "cli-rep", "--tracking-uri", store["uri"], "--out", str(locked)) == 2
        assert one_error_line(capsys.readouterr().err).startswith(f"error: output directory is not writable, --out '{locked}' (")
        assert list(locked.iterdir()) == []
    finally:
        os.chmod(locked, 0o755)


def test_data_stats_and_synth_bad_input(tmp_path, capsys):
    from fedrsu.data.__main__ import main

    assert main(["stats", "--shards", str(tmp_path / "nowhere")]) == 2
    assert one_error_line(capsys.readouterr().err) == (
        f"error: no such directory, --shards '{tmp_path / 'nowhere'}' (give a shard root written by 'convert' or 'synth')")
    (tmp_path / "empty").mkdir()
    assert main(["stats", "--shards", str(tmp_path / "empty")]) == 2
    assert one_error_line(capsys.readouterr().err) == (
        f"error: no shards (<client>/<split>.parquet) found, --shards '{tmp_path / 'empty'}' (give a shard root written "
        "by 'convert' or 'synth')")
    assert list((tmp_path / "empty").iterdir()) == [], "no stats/ directory left behind"
    assert main(["synth", "--clients", "nobody/x", "--out", str(tmp_path / "s")]) == 2
    assert one_error_line(capsys.readouterr().err) == (
        f"error: unknown RSU-SF client 'nobody/x', --clients 'nobody/x' (known: {', '.join(ALL_CLIENT_IDS)})")
    assert main(["synth", "--clients", ",", "--out", str(tmp_path / "s")]) == 2
    assert one_error_line(capsys.readouterr().err).startswith("error: no client ids given, --clients ',' (")
    assert main(["synth", "--workers", "0", "--out", str(tmp_path / "s")]) == 2
    assert one_error_line(capsys.readouterr().err) == "error: option '--workers': must be an integer in [1, 1024], got 0"
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------- internal errors and --verbose
def test_internal_error_is_one_line_and_verbose_shows_the_traceback(tmp_path, capsys, monkeypatch):
    import fedrsu.data.__main__ as data_main

    def broken(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(data_main, "cmd_stats", broken)
    assert data_main.main(["stats", "--shards", str(tmp_path)]) == 1
    assert one_error_line(capsys.readouterr().err) == (
        "error: internal error: RuntimeError: boom (rerun with --verbose for the traceback)")
    for argv in (["stats", "--shards", str(tmp_path), "--verbose"], ["--verbose", "stats", "--shards", str(tmp_path)]):
        assert data_main.main(argv) == 1
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and 'raise RuntimeError("boom")' in err
        assert err.splitlines()[-1] == "error: internal error: RuntimeError: boom (the traceback is above)"


def test_run_cli_classifies_errors():
    assert bad_input_message(UsageError("what", "--opt 'x'", "fix")) == "what, --opt 'x' (fix)"
    assert bad_input_message(FileNotFoundError(2, "No such file or directory", "/x/y")) == (
        "No such file or directory, '/x/y' (check the path)")
    assert bad_input_message(LookupError("no experiment 'e'")) == "no experiment 'e'"
    for bug in (KeyError("k"), IndexError("i"), ValueError("plain"), TypeError("t"), OSError(5, "I/O error")):
        assert bad_input_message(bug) is None, bug
    from fedrsu.config import ConfigError
    from fedrsu.data.shards import ShardError

    assert bad_input_message(ConfigError("fl.rounds", "must be >= 1")) == "config key 'fl.rounds': must be >= 1"
    assert bad_input_message(ShardError("/s/t.parquet", "null in pc1", row=3, column="pc1")) == (
        "shard '/s/t.parquet' row 3 column 'pc1': null in pc1")
    assert run_cli(lambda: 0) == 0

    def interrupted() -> int:
        raise KeyboardInterrupt

    assert run_cli(interrupted) == 130


# --------------------------------------------------------------------------- the real entry points
def _cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=300, cwd=ROOT)


@pytest.mark.slow
def test_entry_points_exit_2_without_a_traceback(tmp_path):
    db = tmp_path / "mlflow.db"
    db.write_bytes(GARBAGE)
    target = tmp_path / "out"
    target.write_text("keep\n")
    rep = _cli("-m", "dashboards.report", "--experiment", "x", "--tracking-uri", f"sqlite:///{db}", "--out",
               str(tmp_path / "r"))
    assert rep.returncode == 2, rep.stderr
    assert one_error_line(rep.stderr).startswith("error: the MLflow store cannot be opened as SQLite")
    syn = _cli("-m", "fedrsu.data", "synth", "--profile", "smoke", "--clients", "ips300/PC1", "--out", str(target))
    assert syn.returncode == 2, syn.stderr
    assert one_error_line(syn.stderr).startswith(f"error: output directory is an existing file, --out '{target}'")
    verbose = _cli("-m", "fedrsu.data", "synth", "--verbose", "--clients", "ips300/PC1", "--out", str(target))
    assert verbose.returncode == 2 and "Traceback (most recent call last)" in verbose.stderr
    assert verbose.stderr.splitlines()[-1].startswith("error: output directory is an existing file")
    assert db.read_bytes() == GARBAGE and target.read_text() == "keep\n" and not (tmp_path / "r").exists()
