"""fedrsu against Flower 1.42's Simulation Engine on the same FedAvg workload, side by side.

The workload (``bench/flower/workload.py``): 17 synthetic RSU clients, FlowNet3D tiny, 512
points, 3 local steps per round, 5 rounds, every client every round, one torch thread per
client. Both harnesses use fedrsu's client, model, data and aggregation code; Flower runs in
its own venv (``flwr[simulation]==1.42`` pins ``ray==2.55.1``), built here on first use under
``build/flower-venv``. Runs alternate (Flower, fedrsu) so both see the same machine noise;
each is a separate process, timed from launch to exit, with its process tree's memory sampled.
The final global weights of both are scored with fedrsu's evaluation on the seen clients.
fedrsu runs twice per repeat: one actor per client (the default, the paper's system model) and
``runtime.clients_per_actor: auto`` (one actor per core, each hosting its share of the clients).

    python bench/vs_flower.py [--repeats 2] [--skip-auto] [--baseline TREE]

``--baseline TREE``: a checkout of an earlier commit (``git archive`` into a folder): its default-mode run
(``fedrsu@base``) joins the alternation, so a change is measured against the same Flower runs. Besides the wall
times the table gives each process tree's peak PSS (shared pages split between the processes: 17 actors share
torch's and open3d's library pages), CPU seconds, and the load average before each run.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench" / "flower"))
sys.path.insert(0, str(REPO / "bench"))

from tools.harness import (FEDRSU_RUNTIME, Harness, check_baseline, ensure_venv,  # noqa: E402
                           evaluate_seen as evaluate, fedrsu_harness, final_weights, max_abs_diff,
                           prepare_workload, run_alternated)

BASE = "fedrsu@base"

VENV = REPO / "build" / "flower-venv"
WORK = REPO / "build" / "vs_flower"


def ensure_flower_venv() -> Path:
    return ensure_venv(VENV, [["torch==2.13.0"], ["flwr[simulation]==1.42.0"], FEDRSU_RUNTIME],
                       "torch 2.13.0 CPU first, then flwr[simulation]==1.42.0")


def summary(runs: list[dict]) -> dict[str, float]:
    med = lambda xs: statistics.median(xs)  # noqa: E731
    return {"wall_s": med([r["wall_s"] for r in runs]), "run_s": med([r["run_s"] for r in runs]),
            "startup_s": med([r["startup_s"] for r in runs]), "round1_s": med([r["rounds_s"][0] for r in runs]),
            "steady_round_s": med([statistics.mean(r["rounds_s"][1:]) for r in runs]),
            "teardown_s": med([r["teardown_s"] for r in runs]), "peak_tree_rss_mib": med([r["peak_mib"] for r in runs]),
            "peak_tree_pss_mib": med([r["peak_pss_mib"] for r in runs]), "cpu_s": med([r["cpu_s"] for r in runs]),
            "load": med([r["load"] for r in runs])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2, help="runs of each harness, alternated")
    ap.add_argument("--skip-auto", action="store_true", help="leave out the clients_per_actor: auto runs")
    ap.add_argument("--baseline", type=Path, help="an earlier checkout whose default-mode run joins in")
    args = ap.parse_args()
    check_baseline(ap, args.baseline)
    flower_python = ensure_flower_venv()
    env, cfg = prepare_workload(WORK)
    harnesses = {
        "flower": Harness(lambda out: [str(flower_python), "bench/flower/run_flower.py", str(out), str(WORK / "raytmp")],
                          env),
        "fedrsu": fedrsu_harness("1", env),
    }
    if not args.skip_auto:
        harnesses["fedrsu_auto"] = fedrsu_harness("auto", env)
    if args.baseline is not None:
        harnesses[BASE] = fedrsu_harness("1", env, args.baseline)

    def line(name: str, rep: int, r: dict) -> str:
        return (f"  {name:<7} run {rep + 1}: {r['wall_s']:6.1f} s launch to exit, "
                f"rounds {[round(x, 2) for x in r['rounds_s']]}")

    results = run_alternated(harnesses, args.repeats, WORK, line)
    finals = final_weights(results)
    max_diff = {n: max_abs_diff(finals["flower"], finals[n]) for n in results if n != "flower"}
    metrics = {n: evaluate(p) for n, p in finals.items()}
    s = {n: summary(r) for n, r in results.items()}
    others = [n for n in results if n != "flower"]
    print(f"\nFedAvg, {len(cfg.data.clients)} clients, {cfg.fl.rounds} rounds, FlowNet3D {cfg.model.preset}, "
          f"{cfg.data.num_points} points, {os.cpu_count()} cores; medians of {args.repeats} runs each")
    print(f"  {'':<32} {'Flower 1.42':>12}" + "".join(f" {n:>12} {'/Flower':>8}" for n in others))
    for key, label in (("wall_s", "launch to exit"), ("run_s", "run call (Ray start to stop)"), ("startup_s", "start-up"),
                       ("round1_s", "round 1"), ("steady_round_s", "rounds 2-5, mean"), ("teardown_s", "teardown"),
                       ("peak_tree_rss_mib", "peak RSS of process tree, MiB"),
                       ("peak_tree_pss_mib", "peak PSS of process tree, MiB"), ("cpu_s", "CPU seconds of process tree"),
                       ("load", "load average before the run")):
        a = s["flower"][key]
        print(f"  {label:<32} {a:12.2f}" + "".join(f" {s[n][key]:12.2f} {s[n][key] / a:8.3f}" for n in others))
    for n in results:
        print(f"  final seen metrics {n:<12} {metrics[n]}")
    print("  max |weight difference| to Flower: " + ", ".join(f"{n} {max_diff[n]:.3g}" for n in others))
    ratio = lambda n, key: round(s[n][key] / s["flower"][key], 3) if n in s else None  # noqa: E731
    rounded = lambda n, key: round(s[n][key], 1) if n in s else None  # noqa: E731
    print(json.dumps({
        "bench": "vs_flower", "wall_ratio": ratio("fedrsu", "wall_s"), "run_ratio": ratio("fedrsu", "run_s"),
        "steady_round_ratio": ratio("fedrsu", "steady_round_s"), "peak_rss_ratio": ratio("fedrsu", "peak_tree_rss_mib"),
        "peak_pss_ratio": ratio("fedrsu", "peak_tree_pss_mib"), "cpu_ratio": ratio("fedrsu", "cpu_s"),
        "base_wall_ratio": ratio(BASE, "wall_s"), "base_peak_rss_ratio": ratio(BASE, "peak_tree_rss_mib"),
        "base_peak_pss_ratio": ratio(BASE, "peak_tree_pss_mib"), "base_cpu_ratio": ratio(BASE, "cpu_s"),
        "auto_peak_pss_ratio": ratio("fedrsu_auto", "peak_tree_pss_mib"),
        "auto_wall_ratio": ratio("fedrsu_auto", "wall_s"), "auto_run_ratio": ratio("fedrsu_auto", "run_s"),
        "auto_steady_round_ratio": ratio("fedrsu_auto", "steady_round_s"),
        "auto_peak_rss_ratio": ratio("fedrsu_auto", "peak_tree_rss_mib"),
        "flower_wall_s": rounded("flower", "wall_s"), "fedrsu_wall_s": rounded("fedrsu", "wall_s"),
        "fedrsu_auto_wall_s": rounded("fedrsu_auto", "wall_s"), "base_wall_s": rounded(BASE, "wall_s"),
        "flower_startup_s": rounded("flower", "startup_s"), "fedrsu_startup_s": rounded("fedrsu", "startup_s"),
        "fedrsu_auto_startup_s": rounded("fedrsu_auto", "startup_s"), "base_startup_s": rounded(BASE, "startup_s"),
        "max_weight_diff": max_diff["fedrsu"], "auto_max_weight_diff": max_diff.get("fedrsu_auto"),
        "base_max_weight_diff": max_diff.get(BASE),
        "seen_epe3d": {n: metrics[n].get("seen/epe3d") for n in results},
        "load": {n: s[n]["load"] for n in results}, "repeats": args.repeats,
    }))


if __name__ == "__main__":
    main()
