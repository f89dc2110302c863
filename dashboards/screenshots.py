"""``python -m dashboards.screenshots``: headless-Chromium pictures of what a researcher sees after a sweep.

Three PNGs under ``--out`` (default ``docs/screenshots``), from a finished sweep in ``--project-dir`` (its
``mlflow.db``; ``--run-smoke`` first runs ``python -m fedrsu.sweep --grid sweeps/smoke.yaml`` there, the
smallest smoke sweep):

- ``runs_view.png``: the runs view the sweep's printed link opens (``viewStateShareKey``: the trials, best first);
- ``trial_charts.png``: the best trial's chart view (its *Model metrics* tab; results first, ``zz/*`` after);
- ``report_table.png``: the report's first table (the generalization table with its zero-flow row), rendered
  from the sweep's report (``report/report.html`` of the parent run) with the report's own style.

A real ``mlflow ui`` serves the store on a free port of 127.0.0.1 for the first two; it is stopped afterwards.
A picture larger than ``--max-kb`` is re-encoded with a 256-colour palette. Needs ``chromium`` on the PATH.
Bad input (no store, no sweep in it, no chromium) is one ``error: ...`` line and exit status 2.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from mlflow.tracking import MlflowClient

from fedrsu.common import tracking_schema as S
from fedrsu.common.cli_errors import UsageError, run_cli

REPO = Path(__file__).resolve().parents[1]
SMOKE_GRID = REPO / "sweeps" / "smoke.yaml"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars"]
NAMES = ("runs_view.png", "trial_charts.png", "report_table.png")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if found is None:
        raise UsageError("chromium is not installed", "chromium", "Debian: apt-get install -y chromium")
    return found


@contextmanager
def mlflow_ui(tracking_uri: str, wait_s: float = 120) -> Iterator[str]:
    """A real ``mlflow ui`` on ``tracking_uri`` (one worker, no job execution), once it answers; its base URL."""
    port = _free_port()
    proc = subprocess.Popen([str(Path(sys.executable).with_name("mlflow")), "ui", "--backend-store-uri", tracking_uri,
                             "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
                            env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                if urllib.request.urlopen(f"{base}/health", timeout=2).read().strip() == b"OK":
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"mlflow ui on {tracking_uri} did not start")
            time.sleep(1)
        yield base
    finally:  # the server and its workers: the process group started here
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def screenshot(browser: str, url: str, path: Path, window: str, profile: Path, scale: float = 1.0) -> Path:
    """Headless Chromium's picture of ``url`` in a ``window`` (``W,H``) CSS pixels wide and high, drawn at ``scale``
    image pixels per CSS pixel (below 1: more of the page in fewer pixels)."""
    out = subprocess.run([browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=30000",
                          f"--window-size={window}", f"--force-device-scale-factor={scale}", f"--screenshot={path}", url],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0 or not path.is_file():
        raise RuntimeError(f"chromium could not take {path.name}: {out.stderr.strip()[-500:]}")
    return path


def shrink(path: Path, max_kb: int) -> Path:
    """Re-encode ``path`` with a 256-colour palette when it is larger than ``max_kb``."""
    if path.stat().st_size <= max_kb * 1024:
        return path
    from PIL import Image

    with Image.open(path) as im:
        im.convert("RGB").quantize(colors=256).save(path, optimize=True)
    return path


def latest_sweep(client: MlflowClient, experiment: str):
    """The experiment's latest sweep parent run that has a report."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise UsageError(f"no experiment {experiment!r} in the store", f"--experiment {experiment}",
                         "run its sweep first; --run-smoke runs sweeps/smoke.yaml")
    parents = client.search_runs([exp.experiment_id], S.tag_filter(S.TAG_KIND, S.KIND_SWEEP),
                                 order_by=["attributes.start_time DESC"])
    if not parents:
        raise UsageError(f"experiment {experiment!r} has no sweep run", f"--experiment {experiment}", "run its sweep first")
    return exp, parents[0]


def best_trial(client: MlflowClient, exp_id: str, parent_run_id: str):
    runs = client.search_runs([exp_id], S.tag_filter(S.TAG_PARENT_RUN, parent_run_id),
                              order_by=[f"metrics.`{S.SEEN_EPE3D}` ASC"])
    if not runs:
        raise UsageError(f"sweep run {parent_run_id} has no trial runs", "--experiment", "run its sweep first")
    return runs[0]


def first_table_page(report_html: str) -> str:
    """A page with the report's style and its first table only (what ``report_table.png`` shows)."""
    style = re.search(r"<style>.*?</style>", report_html, re.S)
    table = re.search(r"<figure class='table'.*?</figure>", report_html, re.S)
    if table is None:
        raise UsageError("the sweep's report has no table", "--experiment", "rerun the sweep or the report")
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>{style.group(0) if style else ''}</head>"
            f"<body>{table.group(0)}</body></html>")


def run_smoke(project_dir: Path) -> None:
    cmd = [sys.executable, "-m", "fedrsu.sweep", "--grid", str(SMOKE_GRID), "--project-dir", str(project_dir)]
    print("running", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def take_screenshots(project_dir: Path, out: Path, experiment: str = "fedrsu-smoke", max_kb: int = 300) -> list[Path]:
    uri = S.default_tracking_uri(project_dir)
    if not (project_dir / S.DEFAULT_STORE).is_file():
        raise UsageError(f"no MLflow store {project_dir / S.DEFAULT_STORE}", f"--project-dir {project_dir}",
                         "give the sweep's project directory, or --run-smoke")
    client = MlflowClient(uri)
    exp, parent = latest_sweep(client, experiment)
    grid = parent.data.tags.get(S.TAG_GRID, "")
    trial = best_trial(client, exp.experiment_id, parent.info.run_id)
    browser = chromium()
    out.mkdir(parents=True, exist_ok=True)
    shots = []
    with tempfile.TemporaryDirectory() as tmp, mlflow_ui(uri) as base:
        tmp = Path(tmp)
        runs_url = f"{base}/{S.ui_runs_path(exp.experiment_id, S.ui_view_key(grid))}"
        charts_url = f"{base}/{S.ui_run_charts_path(exp.experiment_id, trial.info.run_id)}?{S.UI_WORKFLOW_PARAM}"
        shots.append(screenshot(browser, runs_url, out / NAMES[0], "2400,640", tmp / "p0", 0.75))
        shots.append(screenshot(browser, charts_url, out / NAMES[1], "1500,3000", tmp / "p1", 0.5))
        report = Path(client.download_artifacts(parent.info.run_id, f"{S.REPORT_DIR}/report.html", str(tmp)))
        page = tmp / "first_table.html"
        page.write_text(first_table_page(report.read_text()))
        shots.append(screenshot(browser, page.as_uri(), out / NAMES[2], "2300,340", tmp / "p2", 0.8))
    return [shrink(p, max_kb) for p in shots]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dashboards.screenshots", description=__doc__.split("\n\n")[0])
    ap.add_argument("--project-dir", default=".", help="the sweep's project directory (its mlflow.db)")
    ap.add_argument("--experiment", default="fedrsu-smoke", help="the experiment whose latest sweep is shown")
    ap.add_argument("--out", default=str(REPO / "docs" / "screenshots"), help="where the PNGs go")
    ap.add_argument("--run-smoke", action="store_true", help="run sweeps/smoke.yaml in --project-dir first")
    ap.add_argument("--max-kb", type=int, default=300, help="re-encode a PNG larger than this (palette)")
    ap.add_argument("--verbose", action="store_true", help="a traceback with an error")
    args = ap.parse_args(argv)

    def run() -> int:
        project = Path(args.project_dir).resolve()
        if args.run_smoke:
            project.mkdir(parents=True, exist_ok=True)
            run_smoke(project)
        for path in take_screenshots(project, Path(args.out), args.experiment, args.max_kb):
            print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
        return 0

    return run_cli(run, verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
