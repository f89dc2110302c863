"""What the side-by-side benches (``bench/vs_flower.py``, ``bench/vs_pfl.py``) share: a harness's venv, its
environment, one timed run of it as a process tree, the medians of its runs and the score of its final weights."""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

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


def load_average() -> float:
    """The machine's 1-minute load average (``uptime``'s first figure)."""
    with open("/proc/loadavg") as fh:
        return float(fh.read().split()[0])


def run_timed(cmd: list[str], env: dict[str, str], log: Path) -> dict[str, float]:
    """Run ``cmd`` (output to ``log``): launch time (epoch s), wall seconds from launch to exit, the peak RSS and
    PSS of its process tree in MiB, the CPU seconds the tree used, and the load average before it started."""
    load = load_average()
    t_launch = time.time()
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO)
        _, peak = wait_sampling_memory(proc)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[1]} failed (exit {proc.returncode}); see {log}")
    return {"t_launch": t_launch, "wall_s": time.perf_counter() - t0, "peak_mib": peak["rss"],
            "peak_pss_mib": peak["pss"], "cpu_s": peak["cpu_s"], "load": load}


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
