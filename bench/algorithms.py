"""Per-round cost of every FL algorithm relative to FedAvg, side by side in one process.

Tiny FlowNet3D, 2 synthetic RSU clients, the same local work per round; each algorithm's
rounds are timed through the one round loop (no evaluation), interleaved round-robin so
machine noise hits all algorithms alike. The last line is a JSON object of headline figures.

    python bench/algorithms.py [--rounds 2] [--points 128] [--steps 1]
"""
from __future__ import annotations

import argparse
import json
import statistics

import torch

from fedrsu.fl.algorithms import algorithm_names
from fedrsu.config import config_from_dict
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.fl.round import run_round

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--points", type=int, default=128)
    ap.add_argument("--steps", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    exps = {}
    for name in algorithm_names():
        cfg = config_from_dict({"data": {"clients": CLIENTS, "unseen_clients": [], "num_points": args.points},
                                "train": {"max_local_steps": args.steps, "batch_size": 2},
                                "fl": {"algorithm": name, "rounds": args.rounds + 1}})
        exps[name] = in_process_experiment(cfg)
    times: dict[str, list[float]] = {n: [] for n in exps}
    for r in range(args.rounds + 1):  # round 0 warms up
        for name, exp in exps.items():
            rec = run_round(exp.state, exp.algorithm, exp.executor, exp.plan.population, seed=exp.cfg.seed,
                            participation=1.0, stragglers=exp.cfg.fl.stragglers)
            if r:
                times[name].append(rec.duration_s / max(1, sum(rec.client_steps.values())))
    per_step = {n: statistics.median(t) for n, t in times.items()}
    base = per_step["fedavg"]
    print(f"{'algorithm':<12} {'ms/step':>9} {'vs fedavg':>10}")
    for name in sorted(per_step, key=per_step.get):
        print(f"{name:<12} {1e3 * per_step[name]:>9.1f} {per_step[name] / base:>10.2f}")
    ratios = {n: round(v / base, 3) for n, v in per_step.items()}
    hooked = {n: r for n, r in ratios.items() if n not in ("fedavg", "central", "local")}
    print(json.dumps({"bench": "algorithms", "fedavg_ms_per_step": round(1e3 * base, 2),
                      "max_cost_vs_fedavg": max(hooked.values()), "worst": max(hooked, key=hooked.get),
                      **{f"{n}_vs_fedavg": v for n, v in sorted(hooked.items())}}))


if __name__ == "__main__":
    main()
