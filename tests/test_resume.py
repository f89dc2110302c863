"""Interrupt a real sweep (SIGINT to the driver, like Ctrl+C) and continue it with --resume:
the finished trial is skipped, the interrupted one continues from its last round checkpoint,
and MLflow ends with exactly one parent and one child run per trial."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from fedrsu.config import ConfigError

from conftest import tiny_config_dict

pytestmark = pytest.mark.slow
ROUNDS = 5


def write_grid(path: Path) -> tuple[Path, Path]:
    """The grid and its preset (the scale: rounds, points), given by its path: a file in another directory."""
    # one client actor hosts the four clients: what is tested is the sweep's resume, not the actors
    base = tiny_config_dict(runtime={"clients_per_actor": 8})
    base["runtime"].pop("torch_threads")
    del base["fl"], base["data"]["num_points"]  # the preset's
    scale = {"fl": {"rounds": ROUNDS}, "data": {"num_points": 128}}
    preset_file = path.parent / "scales" / "tiny.yaml"
    preset_file.parent.mkdir()
    preset_file.write_text(yaml.safe_dump({"config": scale}))
    path.write_text(yaml.safe_dump({"name": "resumable", "experiment": "fedrsu-resume", "base": base,
                                    "preset": str(preset_file),
                                    "grid": {"fl.algorithm": ["fedavg", "local"]}}))
    return path, preset_file


def children(client: MlflowClient):
    exp = client.get_experiment_by_name("fedrsu-resume")
    if exp is None:
        return [], []
    runs = client.search_runs([exp.experiment_id])
    return [r for r in runs if r.data.tags.get("fedrsu.kind") == "sweep"], [r for r in runs if r.data.tags.get("fedrsu.kind") == "trial"]


def wait_for_mid_sweep(client: MlflowClient, proc: subprocess.Popen, timeout_s: float = 400) -> None:
    """Until one trial finished and the other has logged at least two rounds (so it has a checkpoint)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        try:
            _, kids = children(client)
        except Exception:  # noqa: BLE001 - the store may still be being created by the driver
            kids = []
        done = [r for r in kids if r.info.status == "FINISHED"]
        running = [r for r in kids if r.info.status == "RUNNING"]
        if done and running:
            steps = {m.step for m in client.get_metric_history(running[0].info.run_id, "seen/epe3d")}
            if len(steps) >= 2:
                assert max(steps) < ROUNDS - 1, "the second trial finished before the interrupt; raise ROUNDS"
                return
        time.sleep(0.3)
    raise AssertionError("the sweep never reached the middle of its second trial")


def test_interrupt_and_resume_without_duplicates(ray_local, ray_local_join, tmp_path, monkeypatch):
    """The resume runs in another directory after the preset file is gone, by the command the interrupted sweep
    printed: the sweep's record keeps the grid and the preset by content (every way in, both kinds of preset:
    tests/test_resume_record.py)."""
    from actors.sweep_driver import STATE_FILE, run_sweep

    grid, preset_file = write_grid(tmp_path / "grid.yaml")
    uri = f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    # the interrupted sweep joins the session's Ray (the resume below runs on it too): a Ray of its own would only add
    # its start and its stop
    cmd = [sys.executable, "-m", "fedrsu.sweep", "--grid", str(grid), "--project-dir", str(tmp_path),
           *ray_local_join["address"], "--max-concurrent", "1", "--progress-interval", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                            env=ray_local_join["env"])
    client = MlflowClient(uri)
    try:
        wait_for_mid_sweep(client, proc)
        os.kill(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out[-3000:]
    assert "trials: 1 done, 1 running" in out
    parents, kids = children(client)
    assert len(parents) == 1 and len(kids) == 2
    (finished,) = [r for r in kids if r.info.status == "FINISHED"]
    (interrupted,) = [r for r in kids if r.info.run_id != finished.info.run_id]
    # not a scheduler's stop: KILLED by the trial's own teardown or, when Tune ended its process first (a loaded
    # machine), by the driver closing the interrupted parent (actors.tracking.close_parent_run); never tagged stopped_early
    assert interrupted.info.status == "KILLED" and interrupted.info.end_time is not None
    assert "fedrsu.stopped_early" not in interrupted.data.tags and parents[0].info.status == "KILLED"
    logged_before = {m.step for m in client.get_metric_history(interrupted.info.run_id, "seen/epe3d")}
    (sweep_dir,) = [p.parent for p in (tmp_path / "ray_results").glob(f"*/{STATE_FILE}")]
    assert f"rerun with --resume to continue, from any directory: python -m fedrsu.sweep --grid {grid.resolve()} " \
           f"--resume {sweep_dir}" in out

    preset_file.unlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with pytest.raises(ConfigError, match="no longer expands"):  # a changed grid is not silently resumed
        run_sweep(grid, overrides=["fl.rounds=7"], project_dir=tmp_path, resume=True)

    result = run_sweep(grid, resume=str(sweep_dir), progress_interval_s=5)
    assert (result.errors, result.interrupted, result.finished, result.num_trials) == ([], False, 2, 2)
    assert result.parent_run_id == parents[0].info.run_id and result.path == str(sweep_dir)
    parents, kids = children(client)
    assert len(parents) == 1 and len(kids) == 2  # no duplicate runs
    assert parents[0].info.status == "FINISHED" and parents[0].data.tags["fedrsu.resumes"] == "1"
    assert {r.info.status for r in kids} == {"FINISHED"}
    again = client.get_run(finished.info.run_id)
    assert again.info.end_time == finished.info.end_time  # the finished trial was skipped, not rerun
    assert len(client.get_metric_history(finished.info.run_id, "seen/epe3d")) == ROUNDS
    history = client.get_metric_history(interrupted.info.run_id, "seen/epe3d")
    assert sorted({m.step for m in history}) == list(range(ROUNDS))
    resumed_from = client.get_metric_history(interrupted.info.run_id, S.mlflow_metric_name(S.FAULT_RESUMED_FROM_ROUND))
    assert max(m.value for m in resumed_from) >= 1  # continued from a round checkpoint, not from round 0
    assert sum(1 for m in history if m.step == 0) == 1 and 0 in logged_before  # round 0 was not trained again
