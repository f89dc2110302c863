"""Synthetic RSU-SF generation speed: components, per-client cost, and the default 21-client set.

    python bench/datagen.py            # full run (~5 min on 2 cores): the default set, 21 x 200 train pairs
    python bench/datagen.py --quick    # components, per-client cost and the `small` set only

The headline is the wall time of the default set on all cores (goal: under 3 minutes for the
21 x 200 training pairs) and pairs/s; the parallel speed-up is measured side by side (1 worker
then all workers on the same jobs). The last line is one JSON object of headline figures.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fedrsu.data import lidar  # noqa: E402
from fedrsu.data.camera import render  # noqa: E402
from fedrsu.data.catalog import ALL_CLIENT_IDS  # noqa: E402
from fedrsu.data.generate import generate_many, jobs_for  # noqa: E402
from fedrsu.data.optical_flow import dis_flow  # noqa: E402
from fedrsu.data.scene import build_frame_scene  # noqa: E402
from fedrsu.data.synthetic import SIZES, _Sequence, box_flow, synthesize_pairs  # noqa: E402


def best_of(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def components() -> dict[str, float]:
    seq = _Sequence("dair_v2x/yizhuang02", "test", 0, 3, 0, SIZES["default"], 1)
    scene = build_frame_scene(seq.world, seq.tracks, seq.meshes, 0)
    sweep, image_rays = seq._frame_rays(0)
    rng = np.random.default_rng(0)
    t_lidar = best_of(lambda: lidar.scan(scene, sweep, seq.profile.lidar, rng))
    t_render = best_of(lambda: render(scene, seq.camera, image_rays, rng))
    f1, f2 = seq.frame(0), seq.frame(1)
    t_dis = best_of(lambda: dis_flow(f1.image, f2.image))
    t_gt = best_of(lambda: box_flow(f1.points, f2.points, f1.world_from_stored, f2.world_from_stored, seq.boxes(0, 1)))
    full = seq.camera.scaled(4.0)  # Table 1 resolution, 1920 x 1280
    img = render(scene, full, full.rays(seq.poses[0]).reshape(-1, 6), rng)[0]
    shifted = np.roll(img, 3, axis=1)
    t_dis_full = best_of(lambda: dis_flow(img, shifted), repeat=3)
    t_dis_full_fast = best_of(lambda: dis_flow(img, shifted, "fast"), repeat=3)
    rows = [("DAIR-V2X LiDAR sweep (ray cast + noise)", t_lidar, f"{len(sweep) / t_lidar / 1e6:.1f} M rays/s"),
            (f"camera render {seq.camera.width}x{seq.camera.height}", t_render, f"{len(image_rays) / t_render / 1e6:.1f} M px/s"),
            (f"DIS medium {seq.camera.width}x{seq.camera.height}", t_dis, ""),
            ("DIS medium 1920x1280", t_dis_full, ""),
            ("DIS fast 1920x1280", t_dis_full_fast, ""),
            ("ground truth from boxes", t_gt, f"{len(f1.points)} points")]
    print(f"{'component (one frame / pair, 1 thread)':44s} {'ms':>8s}")
    for name, t, extra in rows:
        print(f"{name:44s} {t * 1e3:8.1f}  {extra}")
    return {"lidar_mrays_per_s": len(sweep) / t_lidar / 1e6, "render_ms": t_render * 1e3, "dis_ms": t_dis * 1e3,
            "dis_ms_1920x1280": t_dis_full * 1e3, "gt_ms": t_gt * 1e3}


def per_client(n: int = 10) -> dict[str, float]:
    print(f"\n{'client (default size, 1 process)':28s} {'ms/pair':>8s}")
    out = {}
    for cid in ALL_CLIENT_IDS:
        t = time.perf_counter()
        synthesize_pairs(cid, "test", n, size="default")  # labels computed for every client
        out[cid] = (time.perf_counter() - t) / n
        print(f"{cid:28s} {out[cid] * 1e3:8.0f}")
    return out


def timed_generation(jobs, workers: int) -> tuple[float, int]:
    t = time.perf_counter()
    results = generate_many(jobs, workers, skip_existing=False)
    return time.perf_counter() - t, sum(r.job.n_pairs for r in results)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    print(f"machine: {cores} cores, load average {os.getloadavg()[0]:.1f} at start\n")
    figures: dict[str, float] = {"bench": "datagen"}
    figures.update(components())
    costs = per_client()
    with tempfile.TemporaryDirectory() as tmp:
        subset = ["dair_v2x/yizhuang02", "lumpi/client0", "ips300/PC1", "campus/rsu1", "vehicle/yizhuang06", "lumpi/client3"]
        one, n_one = timed_generation(jobs_for(subset, "small", 0, Path(tmp) / "w1"), 1)
        many, n_many = timed_generation(jobs_for(subset, "small", 0, Path(tmp) / "wn"), cores)
        print(f"\n'small' set of {len(subset)} clients ({n_one} pairs): 1 worker {one:.1f} s, {cores} workers {many:.1f} s "
              f"-> speed-up {one / many:.2f}x")
        figures.update(parallel_speedup=one / many, small_pairs_per_s=n_many / many)
        if not args.quick:
            jobs = jobs_for(ALL_CLIENT_IDS, "default", 0, Path(tmp) / "default")
            train_s, n_train = timed_generation([j for j in jobs if j.split == "train"], cores)
            test_s, n_test = timed_generation([j for j in jobs if j.split != "train"], cores)
            size = sum(p.stat().st_size for p in (Path(tmp) / "default").rglob("*.parquet"))
            print(f"default set, {cores} workers: {n_train} training pairs in {train_s:.1f} s "
                  f"({n_train / train_s:.1f} pairs/s), {n_test} test pairs in {test_s:.1f} s; "
                  f"total {train_s + test_s:.1f} s, {size / 2**20:.0f} MiB of shards (goal: 21 x 200 in < 180 s)")
            figures.update(default_train_pairs=n_train, default_train_s=train_s, default_all_s=train_s + test_s,
                           pairs_per_s=(n_train + n_test) / (train_s + test_s))
    est = sum(costs[c] * (200 + (40 if c.split("/")[0] in ("dair_v2x", "ips300", "campus") else 0)) for c in ALL_CLIENT_IDS)
    figures["default_estimate_s_from_1_process"] = est / cores
    print(f"estimate from the per-client table: {est:.0f} CPU-s for the default set = {est / cores:.0f} s on {cores} cores")
    print(f"load average {os.getloadavg()[0]:.1f} at the end (other processes share these cores)")
    print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
