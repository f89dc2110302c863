"""The sweep's console: fedrsu's progress and tables by default; the actors' round lines, Ray's
checkpoint lines, Tune's banner and its CSV/JSON/TensorBoard loggers only when asked; no colour
codes when the output is not a terminal; a start-up state until a trial's first round."""
import os
import re
import sys
from pathlib import Path

import pytest
import yaml

from conftest import tiny_config_dict

ESC = "\x1b["


def test_a_starting_trial_shows_its_actors_not_a_round():
    from actors.progress import TrialLine, trial_line

    assert "starting 7 actors, 3/7 ready" in trial_line(TrialLine("[0] a", "RUNNING", 3, {}, (3, 7)))
    assert "round 0/3, actors ready" in trial_line(TrialLine("[0] a", "RUNNING", 3, {}, (7, 7)))
    assert "round 2/3" in trial_line(TrialLine("[0] a", "RUNNING", 3, {"round": 1}, (7, 7)))  # a result wins
    assert "round -/3" in trial_line(TrialLine("[0] a", "RUNNING", 3, {}))  # Ray could not say


def test_startup_counts_read_the_server_and_the_clients_in_its_group():
    from actors.progress import startup_counts

    trial = {"name": "", "state": "ALIVE", "group": "pg1", "worker": "w-trial", "owner": "w-driver"}
    srv = {"name": "fedrsu-server-t1", "state": "PENDING_CREATION", "group": "pg1", "worker": "", "owner": "w-trial"}
    client = lambda state, group="pg1": {"name": "", "state": state, "group": group, "worker": "w", "owner": ""}
    table = [trial, srv, client("ALIVE"), client("ALIVE"), client("PENDING_CREATION"), client("ALIVE", "pg2"),
             {**srv, "state": "DEAD", "group": "pg0"}]
    assert startup_counts(table, "fedrsu-server-t1") == 2  # two live clients; the server still constructing
    assert startup_counts([trial, {**srv, "state": "ALIVE"}, *table[2:]], "fedrsu-server-t1") == 3
    assert startup_counts(table, "fedrsu-server-other") == 0


def test_startup_counts_of_real_actors(ray_local):
    """Against Ray's own actor table: a named 'server' actor that starts two 'client' actors."""
    import ray

    from actors.progress import actor_states, startup_counts

    @ray.remote(num_cpus=0)
    class Client:
        def ping(self):
            return 1

    @ray.remote(num_cpus=0)
    class Server:
        def __init__(self):
            self.clients = [Client.remote() for _ in range(2)]
            ray.get([c.ping.remote() for c in self.clients])

        def ok(self):
            return True

    s = Server.options(name="fedrsu-server-console-test").remote()
    try:
        assert ray.get(s.ok.remote(), timeout=60)
        assert startup_counts(actor_states(), "fedrsu-server-console-test") == 3
    finally:
        ray.kill(s)


def test_console_sets_and_restores_the_environment(monkeypatch):
    from actors.sweep_driver import VERBOSE_ENV, console

    for k in ("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "RAY_AIR_NEW_OUTPUT", "RAY_COLOR_PREFIX", VERBOSE_ENV):
        monkeypatch.delenv(k, raising=False)
    with console():
        assert os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] == "1" and os.environ["RAY_AIR_NEW_OUTPUT"] == "0"
        assert VERBOSE_ENV not in os.environ
        if not sys.stdout.isatty():
            assert os.environ["RAY_COLOR_PREFIX"] == "0"
    assert "TUNE_DISABLE_AUTO_CALLBACK_LOGGERS" not in os.environ and "RAY_AIR_NEW_OUTPUT" not in os.environ
    if not sys.stdout.isatty():  # Ray may still forward actor lines after the console ends: they stay plain
        assert os.environ["RAY_COLOR_PREFIX"] == "0"
    with console(verbose=True, tune_loggers=True, tune_verbose=1):
        assert os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] == "0" and os.environ[VERBOSE_ENV] == "1"
        assert "RAY_AIR_NEW_OUTPUT" not in os.environ
    assert VERBOSE_ENV not in os.environ


def test_tunes_trial_tracebacks_reach_the_console_only_with_verbose():
    """Tune logs a failed trial's traceback on its controller's logger; the sweep prints its own line instead,
    except under --verbose (actors.sweep_driver.TRIAL_FAILURE_RECORDS)."""
    import logging

    from actors.sweep_driver import TRIAL_FAILURE_RECORDS, console

    seen: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    handler = Keep()
    loggers = [logging.getLogger(name) for name in TRIAL_FAILURE_RECORDS]
    for logger in loggers:
        logger.addHandler(handler)
    try:
        for verbose in (False, True):
            with console(verbose=verbose):
                for logger, prefix in zip(loggers, TRIAL_FAILURE_RECORDS.values()):
                    logger.error(f"{prefix} for trial t-000", exc_info=RuntimeError("boom"))
                    logger.error("another error")
        quiet = ["another error"] * len(loggers)  # without --verbose: Tune's failure records dropped, the rest kept
        verbose = [m for prefix in TRIAL_FAILURE_RECORDS.values() for m in (f"{prefix} for trial t-000", "another error")]
        assert seen == quiet + verbose
    finally:
        for logger in loggers:
            logger.removeHandler(handler)


def test_verbose_is_passed_down_from_the_cli(monkeypatch, tmp_path):
    from actors import sweep_driver
    from fedrsu.sweep import main

    seen = {}

    def fake(*a, **kw):
        seen.update(kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep_driver, "run_sweep", fake)
    main(["--grid", "sweeps/smoke.yaml", "--verbose", "--tune-loggers", "--project-dir", str(tmp_path)])
    assert seen["console_verbose"] is True and seen["tune_loggers"] is True
    main(["--grid", "sweeps/smoke.yaml", "--project-dir", str(tmp_path)])
    assert seen["console_verbose"] is False and seen["tune_loggers"] is False


@pytest.mark.slow
def test_a_sweep_console_has_no_forwarded_actor_lines(tmp_path):
    """A real sweep in a fresh process (its own local Ray): no '(ServerActor pid=...)' round lines, no
    'Checkpoint successfully created', no Tune banner or TensorBoard hint, no colour codes, no Tune
    logger files; the progress and the table are there."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    # one client actor hosts every client (the trial starts 2 actors: what is tested is the console, not the actors)
    base = tiny_config_dict(fl={"rounds": 1}, runtime={"clients_per_actor": 8, "torch_threads": 1})
    grid = tmp_path / "g.yaml"
    grid.write_text(yaml.safe_dump({"name": "quiet", "experiment": "fedrsu-test", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg"]}}))
    env = {**os.environ, "PYTHONPATH": str(repo)}
    proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(tmp_path),
                           "--num-cpus", "2", "--progress-interval", "1"], env=env, cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "pid=" not in out and "round 0: sampled" not in out and "Checkpoint successfully created" not in out
    assert "TensorBoard" not in out and "Configuration for experiment" not in out and ESC not in out
    assert "Started a local Ray instance" not in out and "Creating initial MLflow database" not in out
    print("\n".join(ln for ln in out.splitlines() if "starting" in ln or "round 0/" in ln))
    assert re.search(r"starting (\d+) actors, \d+/\1 ready", out)  # the start-up state, not "round -/1"
    assert "[quiet 00:" in out and "1/1 trials finished" in out and re.search(r"done +\[0\] algorithm=fedavg", out)
    assert not list(tmp_path.glob("ray_results/*/*/events.out.tfevents*"))
    assert not list(tmp_path.glob("ray_results/*/*/progress.csv"))
    assert list(tmp_path.glob("ray_results/*/*/result.json"))  # Tune reads its results back from it
    assert "Failed to fetch metrics" not in out
    # the printed MLflow UI link opens the view the sweep saved in its experiment (actors.runs_view)
    link = re.search(r"http://127\.0\.0\.1:5000/#/experiments/(\d+)/runs\?\S*viewStateShareKey=(fedrsu-quiet)\b", out)
    assert link, out[-2000:]
    from mlflow.tracking import MlflowClient
    tags = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").get_experiment(link.group(1)).tags
    assert "quiet" in tags[f"mlflow.sharedViewState.{link.group(2)}"]


@pytest.mark.slow
def test_a_failed_trial_is_one_line_with_its_run_and_error_file(tmp_path):
    """A real sweep whose one trial fails (its client's actor dies in every round): without --verbose no Ray
    traceback, one line naming the reason, the trial's MLflow run and Tune's error.txt, which has the traceback."""
    import subprocess

    from mlflow.tracking import MlflowClient

    from fedrsu.common import tracking_schema as S

    repo = Path(__file__).resolve().parents[1]
    client_id = tiny_config_dict()["data"]["clients"][0]
    base = tiny_config_dict(fl={"rounds": 2}, runtime={"clients_per_actor": "auto", "torch_threads": 1,
                                                      "inject": {"crash": {client_id: [0, 1]}}})
    grid = tmp_path / "g.yaml"
    grid.write_text(yaml.safe_dump({"name": "failing", "experiment": "fedrsu-test", "base": base,
                                    "grid": {"fl.algorithm": ["fedavg"]}}))
    proc = subprocess.run([sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(tmp_path),
                           "--num-cpus", "2", "--max-failures", "0", "--progress-interval", "60"],
                          env={**os.environ, "PYTHONPATH": str(repo)}, cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 1, (proc.stdout + proc.stderr)[-4000:]
    assert "Traceback" not in proc.stdout + proc.stderr and "Trial task failed" not in proc.stderr
    lines = proc.stderr.splitlines()
    at = lines.index("1 trial(s) failed (--verbose prints each traceback as it happens):")
    [run] = [r for r in MlflowClient(S.default_tracking_uri(tmp_path)).search_runs(
        [MlflowClient(S.default_tracking_uri(tmp_path)).get_experiment_by_name("fedrsu-test").experiment_id])
        if r.data.tags.get(S.TAG_KIND) == S.KIND_TRIAL]
    line = lines[at + 1]
    assert line.startswith(f"  {run.data.tags[S.TAG_TRIAL]}: ClientFailuresError: after round 1: client '{client_id}'")
    match = re.search(rf"\(MLflow run {run.info.run_id}; traceback: (\S+/error\.txt)\)$", line)
    record = Path(match.group(1)).read_text() if match else ""
    assert record.startswith("Failure # 1") and 'File "' in record and "ClientFailuresError" in record
    assert run.info.status == "FAILED"
