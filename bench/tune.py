"""A search under ASHA against the same search space run in full, side by side in one run.

The smoke task (FedAvg, five synthetic RSUs, tiny FlowNet3D, ``data.val_share: 0.3``), the client learning rate
over the same choices both times (Tune's grid, one trial per value, in a seeded random order, one trial at a
time): once with every trial running every round,
once under ASHA (grace 1 round, reduction factor 3). For each: the trial rounds run, the wall time, and the
validation metric (``val/seen/loss``) of its best configuration. Goal: ASHA within 2 % of the full grid's best at
no more than 40 % of its trial rounds. The last line is one JSON object of the headline figures.

    python bench/tune.py            # about 8 minutes on 2 cores
    python bench/tune.py --quick    # fewer learning rates and rounds
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from fedrsu.common import tracking_schema as S

CLIENTS = ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08", "lumpi/client0", "ips300/PC1"]


def grid(path: Path, lrs: list[float], rounds: int, scheduler: dict) -> Path:
    path.write_text(yaml.safe_dump({
        "name": path.stem, "experiment": f"bench-tune-{path.stem}",
        "base": {"data": {"clients": CLIENTS, "unseen_clients": [], "num_points": 256, "synthetic_size": "smoke",
                          "val_share": 0.3},
                 "model": {"backbone": "flownet3d", "preset": "tiny"}, "train": {"batch_size": 2},
                 "fl": {"rounds": rounds}, "eval": {"max_pairs": 2}, "runtime": {"clients_per_actor": "auto"}},
        "grid": {"fl.algorithm": ["fedavg"]},
        "search": {"metric": "val/seen/loss", "mode": "min", "num_samples": 1, "searcher": "grid",
                   "scheduler": scheduler, "space": {"train.lr": {"choice": lrs}}}}))
    return path


def run(path: Path, project: Path) -> dict[str, float]:
    from mlflow.tracking import MlflowClient

    from actors.sweep_driver import run_sweep

    t0 = time.perf_counter()
    result = run_sweep(path, project_dir=project, max_concurrent=1, progress_interval_s=60)
    wall = time.perf_counter() - t0
    assert not result.errors and not result.interrupted, result.errors
    client = MlflowClient(result.tracking_uri)
    parent = client.get_run(result.parent_run_id)
    summary = json.loads(Path(client.download_artifacts(result.parent_run_id, S.SEARCH_SUMMARY, str(project))).read_text())
    (point,) = summary["points"]
    return {"wall_s": wall, "rounds": parent.data.metrics[S.SEARCH_ROUNDS_RUN], "full": parent.data.metrics[S.SEARCH_ROUNDS_FULL],
            "best": point[summary["metric"]], "best_lr": point["best train.lr"], "stopped": parent.data.metrics[S.SEARCH_STOPPED]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("FEDRSU_CACHE", tempfile.mkdtemp(prefix="fedrsu_tune_"))
    # in a seeded random order: Tune's grid runs the choices in list order, and ASHA (asynchronous) promotes a trial
    # that beats the ones before it at a rung, so an ascending list towards the best value would promote them all
    lrs = [float(x) for x in np.random.default_rng(0).permutation(np.geomspace(1e-4, 3e-2, 5 if args.quick else 9))]
    rounds = 3 if args.quick else 6
    work = Path(tempfile.mkdtemp(prefix="bench_tune_"))
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=512 * 1024**2)
    try:
        full = run(grid(work / "full.yaml", lrs, rounds, {"type": "none"}), work / "full")
        asha = run(grid(work / "asha.yaml", lrs, rounds, {"type": "asha", "grace_period": 1, "reduction_factor": 3}),
                   work / "asha")
    finally:
        ray.shutdown()
    print(f"{'':<6} {'trial rounds':>13} {'wall s':>8} {'best val/seen/loss':>19} {'at lr':>9} {'stopped':>8}")
    for name, r in (("grid", full), ("ASHA", asha)):
        print(f"{name:<6} {r['rounds']:>8.0f}/{r['full']:<4.0f} {r['wall_s']:>8.1f} {r['best']:>19.5f} {r['best_lr']:>9.2e} {r['stopped']:>8.0f}")
    gap = (asha["best"] - full["best"]) / full["best"]
    share = asha["rounds"] / full["rounds"]
    print(f"ASHA: {share:.0%} of the grid's trial rounds, {asha['wall_s'] / full['wall_s']:.2f}x its wall time, best "
          f"{gap:+.1%} against the grid's best")
    print(json.dumps({"bench": "tune", "asha_rounds_share": round(share, 3), "asha_best_gap": round(gap, 4),
                      "asha_wall_ratio": round(asha["wall_s"] / full["wall_s"], 3), "grid_wall_s": round(full["wall_s"], 1),
                      "asha_wall_s": round(asha["wall_s"], 1), "learning_rates": len(lrs), "rounds": rounds,
                      "quick": args.quick}))


if __name__ == "__main__":
    main()
