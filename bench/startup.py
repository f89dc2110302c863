"""Where a hosted trial's start-up goes: the vs_pfl / vs_flower workload (``runtime.clients_per_actor: auto``) started
as ``bench/flower/run_fedrsu.py`` starts it, phase by phase, and the CPU every process of the local Ray spent.

Phases (driver wall clock): Ray's own start (``init_local_ray``), the placement group, the client actors' start
until all answer ``ready()`` (split, per actor, into waiting for its worker process, the worker's start until it
runs the actor's constructor, and the constructor: data, model and open3d), round 1 and a steady round (round 1
minus round 2: the first call's extra cost). On a 2-core machine start-up is CPU-bound, so the CPU seconds of
each kind of process (GCS, raylet, Ray's Python agents, the idle workers Ray prestarts, the client actors) over
the start say what competes with what.

Variants, run alternately within each repeat: ``plain`` (Ray's defaults), ``lean`` (no autoscaler or log
monitor: ``init_local_ray(lean=True)``; the client actors created after the initial model, as before issue 33's
last changes), ``preload`` (lean, and the workers Ray starts import ``actors.client_actor`` before they get
work), ``early`` (lean, the client actors created before this process builds the initial model:
``local_server(early_hosts=True)``), ``noapi`` (early, and no API server: what ``init_local_ray(lean=True)`` without
the dashboard starts now, as ``actors.launch.local_server`` and ``bench/flower/run_fedrsu.py`` do; the other lean
variants keep the API server with ``api_server=True``),
``noapi_noprestart`` (noapi, no idle workers prestarted: ``prestart=False``), ``noapi_preload`` (noapi and preload).
``plain`` also creates the actors early.

    python bench/startup.py [--repeats 2] [--variants lean,early,noapi,noapi_noprestart]   # a line per run, one JSON line of medians
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench" / "flower"))
sys.path.insert(0, str(REPO / "bench"))

from tools.harness import harness_env, load_average  # noqa: E402
from tools.proctree import descendants  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
ROLES = (("gcs_server", "gcs_server"), ("raylet", "raylet"), ("dashboard/agent.py", "dashboard agent"),
         ("DashboardAgent", "dashboard agent"), ("RuntimeEnvAgent", "runtime env agent"),
         ("runtime_env/agent", "runtime env agent"), ("log_monitor", "log monitor"), ("monitor.py", "autoscaler monitor"),
         ("dashboard.py", "dashboard / API server"), ("ClientHost", "client actors"), ("default_worker", "idle workers"),
         ("ray::IDLE", "idle workers"), ("ray::", "other workers"))


def role(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return "gone"
    return next((name for key, name in ROLES if key in cmd), "other")


def cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


def process_start(pid: int) -> float:
    """Wall time (epoch s) process ``pid`` started."""
    btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime"))
    return btime + int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]) / TICK


def cpu_by_role() -> dict[str, float]:
    """CPU seconds so far of every process below this one (Ray's), summed by role."""
    out: dict[str, float] = {}
    for pid in descendants(os.getpid()):
        r = role(pid)
        out[r] = out.get(r, 0.0) + cpu_seconds(pid)
    return out


# (init_local_ray's options, local_server's options) of each variant
VARIANTS = {"plain": ({"api_server": True}, {}), "lean": ({"lean": True, "api_server": True}, {"early_hosts": False}),
            "preload": ({"lean": True, "api_server": True, "preload_modules": ("actors.client_actor",)},
                        {"early_hosts": False}),
            "early": ({"lean": True, "api_server": True}, {}),
            "noapi": ({"lean": True}, {}),  # what actors.launch.local_server and bench/flower/run_fedrsu.py start now
            "noapi_noprestart": ({"lean": True, "prestart": False}, {}),
            "noapi_preload": ({"lean": True, "preload_modules": ("actors.client_actor",)}, {})}


def one_start(variant: str) -> dict:
    import ray

    from actors.launch import local_server
    from actors.local_ray import init_local_ray
    from workload import workload_config

    cfg = workload_config("auto")
    t0 = time.time()
    init_local_ray(num_cpus=os.cpu_count(), include_dashboard=False, object_store_memory=200 * 1024**2,
                   log_to_driver=False, **VARIANTS[variant][0])
    t_ray = time.time()
    cpu_ray = cpu_by_role()
    with local_server(cfg, **VARIANTS[variant][1]) as exp:
        t_ready = time.time()
        cpu_ready = cpu_by_role()
        pids = [info["pid"] for info in exp.executor.host_info.values()]
        worker_started = [process_start(p) - t0 for p in pids]
        rounds = []
        for _ in range(2):
            t = time.time()
            exp.step()
            rounds.append(time.time() - t)
    ray.shutdown()
    return {"ray_init_s": t_ray - t0, "actors_ready_s": t_ready - t_ray, "startup_s": t_ready - t0,
            "worker_started_after_s": worker_started, "round1_s": rounds[0], "round2_s": rounds[1],
            "first_call_extra_s": rounds[0] - rounds[1], "cpu_during_ray_init": cpu_ray,
            "cpu_until_ready": cpu_ready, "load": load_average()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--variants", default="lean,early,noapi,noapi_noprestart", help=f"comma-separated, of {', '.join(VARIANTS)}")
    args = ap.parse_args()
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"--variants: unknown {bad}; known: {', '.join(VARIANTS)}")
    from fedrsu.data.training.sources import ensure_synthetic_dataset
    from workload import workload_config

    os.environ.update(harness_env())
    ensure_synthetic_dataset(workload_config().data, list(workload_config().data.clients))
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for rep in range(args.repeats):
        for variant in variants:
            r = one_start(variant)
            runs[variant].append(r)
            print(f"{variant} run {rep + 1} (load {r['load']:.2f}): start-up {r['startup_s']:.2f} s = Ray's start {r['ray_init_s']:.2f} s"
                  f" + actors until ready {r['actors_ready_s']:.2f} s; the actors' workers started "
                  f"{[round(x, 2) for x in r['worker_started_after_s']]} s after launch; round 1 {r['round1_s']:.2f} s, "
                  f"round 2 {r['round2_s']:.2f} s")
            print("  CPU s by process until ready: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(
                r["cpu_until_ready"].items(), key=lambda kv: -kv[1])))
    out: dict = {"bench": "startup", "repeats": args.repeats}
    for v, rs in runs.items():
        med = lambda key: round(statistics.median(r[key] for r in rs), 3)  # noqa: E731
        roles = sorted({k for r in rs for k in r["cpu_until_ready"]})
        out.update({f"{v}_{k}": med(k) for k in ("startup_s", "ray_init_s", "actors_ready_s", "round1_s", "round2_s",
                                                  "first_call_extra_s", "load")})
        out.update({f"{v}_cpu_{k.replace(' / ', '_').replace(' ', '_')}_s":
                    round(statistics.median(r["cpu_until_ready"].get(k, 0.0) for r in rs), 2) for k in roles})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
