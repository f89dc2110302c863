"""Synthetic RSU-SF generation speed: components, per-client cost, and the default 21-client set.

    python bench/datagen.py            # full run (~5 min on 2 cores): the default set, 21 x 200 train pairs
    python bench/datagen.py --quick    # components, per-client cost and the `small` set only

The headline is the time of the default set on all cores (goal: under 3 minutes for the 21 x 200
training pairs) and pairs/s, as wall time and as the workers' CPU seconds divided by the cores
(what idle cores would take: other engineers share this machine, so the wall time is inflated
by their load, which is printed); the parallel speed-up is measured side by side (1 worker then
all workers on the same jobs). The last line is one JSON object of headline figures.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fedrsu.catalog import ALL_CLIENT_IDS  # noqa: E402
from fedrsu.data.optical_flow import dis_flow  # noqa: E402
from fedrsu.data.sim import lidar, visibility  # noqa: E402
from fedrsu.data.sim.camera import camera_for, render, shade  # noqa: E402
from fedrsu.data.sim.generate import generate_many, jobs_for  # noqa: E402
from fedrsu.data.sim.scene import ActorMeshes, build_frame_scene  # noqa: E402
from fedrsu.data.sim.synthetic import SIZES, _Sequence, box_flow, splits_for, synthesize_pairs  # noqa: E402


def best_of(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def components() -> dict[str, float]:
    seq = _Sequence("dair_v2x/yizhuang02", "train", 0, 3, 0, SIZES["default"], 1)
    static = build_frame_scene(seq.world, [], ActorMeshes.of([]), 0)
    scene = build_frame_scene(seq.world, seq.tracks, seq.meshes, 1)
    pose = seq.poses[0]
    world_from_sensor = pose @ lidar.stored_from_sensor(seq.profile.mount)
    spec = seq.profile.lidar
    sweep = lidar.sweep_rays(spec, world_from_sensor)
    base = lidar.object_distances(static, sweep)
    rng = np.random.default_rng(0)
    t_lidar = best_of(lambda: lidar.scan(scene, sweep, spec, rng))
    t_lidar_inc = best_of(lambda: lidar.scan(scene, sweep, spec, rng, distances=lidar.object_distances(
        scene, sweep, base=base, candidates=visibility.lidar_candidates(spec, world_from_sensor, seq.tracks, 1))))
    image_rays = seq.camera.rays(pose).reshape(-1, 6)
    image_base = shade(static, image_rays, seq.camera.height)
    t_render = best_of(lambda: render(scene, seq.camera, image_rays, rng))
    t_render_inc = best_of(lambda: render(scene, seq.camera, image_rays, rng, base=image_base,
                                          pixels=visibility.camera_candidates(seq.camera, pose, seq.tracks, 1)))
    f1, f2 = seq.frame(0), seq.frame(1)
    t_dis = best_of(lambda: dis_flow(f1.image, f2.image))
    boxes = seq.boxes(0, 1)
    t_gt = best_of(lambda: box_flow(f1.points, f2.points, f1.world_from_stored, f2.world_from_stored, boxes))
    full = camera_for(seq.profile)  # Table 1 resolution, 1920 x 1280
    img = render(scene, full, full.rays(pose).reshape(-1, 6), rng)[0]
    shifted = np.roll(img, 3, axis=1)
    t_dis_full = best_of(lambda: dis_flow(img, shifted), repeat=3)
    t_dis_full_fast = best_of(lambda: dis_flow(img, shifted, "fast"), repeat=3)
    w, h = seq.camera.width, seq.camera.height
    rows = [("DAIR-V2X LiDAR sweep, full cast", t_lidar, f"{len(sweep) / t_lidar / 1e6:.1f} M rays/s"),
            ("DAIR-V2X LiDAR sweep, re-cast near actors", t_lidar_inc, f"{t_lidar / t_lidar_inc:.1f}x faster, same points"),
            (f"camera render {w}x{h}, full", t_render, f"{len(image_rays) / t_render / 1e6:.1f} M px/s"),
            (f"camera render {w}x{h}, re-cast near actors", t_render_inc, f"{t_render / t_render_inc:.1f}x faster, same image"),
            (f"DIS medium {w}x{h}", t_dis, ""),
            ("DIS medium 1920x1280", t_dis_full, ""),
            ("DIS fast 1920x1280", t_dis_full_fast, ""),
            ("ground truth from boxes", t_gt, f"{len(f1.points)} points, {len(boxes)} boxes")]
    print(f"{'component (one frame / pair, 1 thread)':44s} {'ms':>8s}")
    for name, t, extra in rows:
        print(f"{name:44s} {t * 1e3:8.1f}  {extra}")
    return {"lidar_mrays_per_s": len(sweep) / t_lidar / 1e6, "lidar_recast_speedup": t_lidar / t_lidar_inc,
            "render_recast_speedup": t_render / t_render_inc, "dis_ms": t_dis * 1e3,
            "dis_ms_1920x1280": t_dis_full * 1e3, "gt_ms": t_gt * 1e3}


def per_client(n: int = 10) -> float:
    """CPU seconds per pair by client and split; returns the CPU seconds the default set needs."""
    print(f"\n{'client (default size, 1 process)':28s} {'train CPU-ms/pair':>18s} {'test CPU-ms/pair':>17s}")
    total = 0.0
    for cid in ALL_CLIENT_IDS:
        row = []
        for split, count in splits_for(cid, "default").items():
            t = time.process_time()
            synthesize_pairs(cid, split, n, size="default")
            row.append((time.process_time() - t) / n)
            total += row[-1] * count
        print(f"{cid:28s} {row[0] * 1e3:18.0f} {row[1] * 1e3 if len(row) > 1 else float('nan'):17.0f}")
    return total


def timed_generation(jobs, workers: int) -> tuple[float, float, int]:
    """Wall time and worker CPU seconds in fresh worker processes (cold caches, as a real run), pairs made."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    results = generate_many(jobs, workers, skip_existing=False, in_process=False)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, sum(r.job.n_pairs for r in results)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    cv2.setNumThreads(1)  # as in the generation workers: one thread per process
    print(f"machine: {cores} cores, load average {os.getloadavg()[0]:.1f} at start\n")
    figures: dict[str, float] = {"bench": "datagen"}
    figures.update(components())
    cpu_s = per_client()
    with tempfile.TemporaryDirectory() as tmp:
        subset = ["dair_v2x/yizhuang02", "lumpi/client0", "ips300/PC1", "campus/rsu1", "vehicle/yizhuang06", "lumpi/client3"]
        one, one_cpu, n_one = timed_generation(jobs_for(subset, "small", 0, Path(tmp) / "w1"), 1)
        many, many_cpu, n_many = timed_generation(jobs_for(subset, "small", 0, Path(tmp) / "wn"), cores)
        print(f"\n'small' set of {len(subset)} clients ({n_one} pairs): 1 worker {one:.1f} s ({one_cpu:.1f} CPU-s), "
              f"{cores} workers {many:.1f} s ({many_cpu:.1f} CPU-s) -> speed-up {one / many:.2f}x")
        figures.update(parallel_speedup=one / many, small_pairs_per_s=n_many / many)
        if not args.quick:
            jobs = jobs_for(ALL_CLIENT_IDS, "default", 0, Path(tmp) / "default")
            train_s, train_cpu, n_train = timed_generation([j for j in jobs if j.split == "train"], cores)
            test_s, test_cpu, n_test = timed_generation([j for j in jobs if j.split != "train"], cores)
            size = sum(p.stat().st_size for p in (Path(tmp) / "default").rglob("*.parquet"))
            print(f"default set, {cores} workers: {n_train} training pairs in {train_s:.1f} s wall / {train_cpu:.1f} CPU-s "
                  f"({n_train / train_s:.1f} pairs/s), {n_test} test pairs in {test_s:.1f} s / {test_cpu:.1f} CPU-s; "
                  f"{size / 2**20:.0f} MiB of shards")
            print(f"  21 x 200 training pairs on {cores} idle cores: {train_cpu / cores:.1f} s (CPU-s / cores; goal < 180 s); "
                  f"whole default set {(train_cpu + test_cpu) / cores:.1f} s")
            figures.update(default_train_pairs=n_train, default_train_wall_s=train_s, default_train_cpu_s=train_cpu,
                           default_train_s_on_idle_cores=train_cpu / cores,
                           default_all_s_on_idle_cores=(train_cpu + test_cpu) / cores,
                           pairs_per_s_wall=(n_train + n_test) / (train_s + test_s),
                           pairs_per_s_idle_cores=(n_train + n_test) / ((train_cpu + test_cpu) / cores))
    figures["default_cpu_s_from_table"] = cpu_s
    print(f"from the per-client table: {cpu_s:.0f} CPU-s for the default set = {cpu_s / cores:.0f} s on {cores} idle cores")
    print(f"load average {os.getloadavg()[0]:.1f} at the end (other processes share these cores)")
    print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
