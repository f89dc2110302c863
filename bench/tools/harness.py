"""What the side-by-side benches (``bench/vs_flower.py``, ``bench/vs_pfl.py``) share: a harness's venv, its
environment, one timed run of it as a process tree, runs of several harnesses alternated, a base tree's runs, the
medians of its runs and the score of its final weights."""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from tools.proctree import wait_sampling_memory

REPO = Path(__file__).resolve().parents[2]


def ensure_venv(venv: Path, installs: list[list[str]], what: str) -> Path:
    """``venv``'s python, the venv built first if missing: each of ``installs`` is one ``pip install`` (torch CPU
    first, so the framework's own pins do not pull a CUDA build); ``what`` names them for the log line."""
    python = venv / "bin" / "python"
    if python.exists():
        return python
    print(f"building {venv} ({what}) ...", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    for packages in installs:
        subprocess.run([str(venv / "bin" / "pip"), "install", "-q", *packages], check=True)
    return python


# what fedrsu's model and data code needs in a framework's venv besides torch
FEDRSU_RUNTIME = ["numpy", "pyarrow", "open3d", "pyyaml", "opencv-python-headless"]


def harness_env() -> dict[str, str]:
    """The environment every harness runs in: this tree on the path, one data cache (``FEDRSU_CACHE``, also set
    here), no telemetry, no Ray cluster to join."""
    cache = os.environ.get("FEDRSU_CACHE", str(REPO / "build" / "fedrsu-cache"))
    os.environ["FEDRSU_CACHE"] = cache
    env = {**os.environ, "FEDRSU_CACHE": cache, "PYTHONPATH": str(REPO), "RAY_USAGE_STATS_ENABLED": "0",
           "FLWR_TELEMETRY_ENABLED": "0", "FLWR_DISABLE_UPDATE_CHECK": "1"}
    env.pop("RAY_ADDRESS", None)
    return env


def prepare_workload(work: Path):
    """The environment every harness runs in (:func:`harness_env`) and the workload's config, with ``work`` made
    and the workload's data generated before any harness starts."""
    from fedrsu.data.training.sources import ensure_synthetic_dataset
    from workload import workload_config

    work.mkdir(parents=True, exist_ok=True)
    env = harness_env()  # sets FEDRSU_CACHE here first: the data below goes where the harnesses read it
    cfg = workload_config()
    ensure_synthetic_dataset(cfg.data, list(cfg.data.clients))
    return env, cfg


def load_average() -> float:
    """The machine's 1-minute load average (``uptime``'s first figure)."""
    with open("/proc/loadavg") as fh:
        return float(fh.read().split()[0])


def run_timed(cmd: list[str], env: dict[str, str], log: Path, cwd: Path = REPO) -> dict[str, float]:
    """Run ``cmd`` in ``cwd`` (output to ``log``): launch time (epoch s), wall seconds from launch to exit, the peak
    RSS and PSS of its process tree in MiB, the CPU seconds the tree used, and the load average before it started."""
    load = load_average()
    t_launch = time.time()
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, cwd=cwd)
        _, peak = wait_sampling_memory(proc)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[1]} failed (exit {proc.returncode}); see {log}")
    return {"t_launch": t_launch, "wall_s": time.perf_counter() - t0, "peak_mib": peak["rss"],
            "peak_pss_mib": peak["pss"], "cpu_s": peak["cpu_s"], "load": load}


@dataclass(frozen=True)
class Harness:
    """One contender: its command for an output stem (it writes ``stem.json`` and ``stem.npz``), its environment,
    the folder it starts in."""
    cmd: Callable[[Path], list[str]]
    env: dict[str, str]
    cwd: Path = field(default=REPO)


def fedrsu_harness(mode: str, env: dict[str, str], tree: Path = REPO) -> Harness:
    """``bench/flower/run_fedrsu.py`` of ``tree`` in ``mode`` (``1``, ``auto``, ``inprocess``). A base tree's run
    starts in that tree with it on the path: Ray's workers put the driver's working directory on their path, so
    started from this tree's folder a base driver's actors would import this tree's fedrsu."""
    tree = tree.resolve()
    return Harness(lambda out: [sys.executable, str(tree / "bench" / "flower" / "run_fedrsu.py"), str(out), mode],
                   env if tree == REPO else {**env, "PYTHONPATH": str(tree)}, tree)


def check_baseline(ap: argparse.ArgumentParser, baseline: Path | None) -> None:
    """``--baseline``: a checkout that has the fedrsu harness, else the parser's error (exit 2)."""
    if baseline is not None and not (baseline / "bench" / "flower" / "run_fedrsu.py").is_file():
        ap.error(f"--baseline {baseline}: no bench/flower/run_fedrsu.py there")


def run_alternated(harnesses: dict[str, Harness], repeats: int, work: Path,
                   line: Callable[[str, int, dict], str]) -> dict[str, list[dict]]:
    """``repeats`` rounds of one run of each harness in turn (so all see the same machine noise): per name, its runs
    (the harness's own report, :func:`run_timed`'s figures, ``out``: the output stem), each printed as ``line(name,
    repeat, run)``."""
    results: dict[str, list[dict]] = {name: [] for name in harnesses}
    for rep in range(repeats):
        for name, h in harnesses.items():
            out = work / f"{name.replace('@', '_')}_{rep}"
            timed = run_timed(h.cmd(out), h.env, out.with_suffix(".log"), h.cwd)
            run = {**json.loads(out.with_suffix(".json").read_text()), **timed, "out": str(out)}
            results[name].append(run)
            print(line(name, rep, run), flush=True)
    return results


def final_weights(results: dict[str, list[dict]]) -> dict[str, dict[str, np.ndarray]]:
    """Each harness's final global weights (its last run's)."""
    return {n: dict(np.load(Path(r[-1]["out"]).with_suffix(".npz"))) for n, r in results.items()}


def median_of(runs: list[dict], key) -> float:
    """Median over ``runs`` of ``key`` (a field name, or a function of one run)."""
    return statistics.median([key(r) if callable(key) else r[key] for r in runs])


def evaluate_seen(params: dict[str, np.ndarray]) -> dict[str, float]:
    """fedrsu's evaluation of ``params`` on the workload's (seen) clients."""
    from fedrsu.fl.evaluate import evaluate_models
    from fedrsu.runs.in_process import in_process_experiment
    from workload import workload_config

    exp = in_process_experiment(workload_config())
    out = evaluate_models(exp.executor, exp.algorithm, exp.plan, params)
    return {k: v for k, v in out.items() if k.startswith("seen/")}


def max_abs_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray], keys=None) -> float:
    """Largest absolute difference between the weights of ``a`` and ``b`` over ``keys`` (default: ``b``'s)."""
    return max(float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)))) for k in (keys or b))
