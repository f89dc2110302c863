"""Neighbour ops: open3d KD-tree indices + torch gathers vs dense torch, side by side in one run.

Headline: the Chamfer loss of Eq. (1), both directions, forward + backward at 8192 points
(B=2), with kNN indices from open3d against the same loss from a ``torch.cdist`` distance
matrix (goal: >= 20x faster, values within 1e-5). Also kNN (k=16), the ball query (r=1.5,
k=64, CUDA semantics) and 3-NN interpolation against ``torch.cdist`` + top-k versions, and
farthest-point sampling (N -> N/2) against a torch loop, at 2048 / 4096 / 8192 points. Clouds are LiDAR-like (a ground
plane plus boxes, +-40 m, centred). Times are the minimum over ``--reps`` runs, the two
implementations alternating so machine noise hits both.

The crossover tables are what set ``fedrsu.sceneflow.ops.KNN_DENSE_MAX_ENTRIES`` and ``BALL_DENSE_MAX_ENTRIES``
(the default CPU search ``auto``): one training step (forward, the paper's loss, backward; batch 2, one torch thread, as a client actor
runs it) of FlowNet3D, FlowStep3D and PointPWC-Net ``tiny`` at 512 to 2,048 points of the vs_flower workload's
synthetic RSU clouds (``bench/flower/workload.py``; the ball query's cost in open3d grows with the hits, so the
clouds are the workload's, not the LiDAR-like ones above), with every search forced to open3d's KD-tree and then
to the dense torch search. Last line: one JSON object.

    python bench/ops.py [--reps 5] [--batch 2] [--threads 2] [--crossover-only]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from fedrsu.config import LossConfig
from fedrsu.sceneflow import fps, ops
from fedrsu.sceneflow.backbones import build_backbone
from fedrsu.sceneflow.losses import chamfer_loss, self_supervised_loss

CROSSOVER_POINTS = (512, 1024, 2048)
CROSSOVER_BACKBONES = ("flownet3d", "flowstep3d", "pointpwc")


def lidar_like(n: int, rng: np.random.Generator) -> np.ndarray:
    """60 % ground plane and 30 box clusters within +-40 m, centred on the centroid."""
    n_ground = int(0.6 * n)
    ground = np.c_[rng.uniform(-40, 40, (n_ground, 2)), rng.normal(0, 0.03, n_ground)]
    centres = np.c_[rng.uniform(-35, 35, (30, 2)), rng.uniform(0.5, 1.5, 30)]
    which = rng.integers(0, 30, n - n_ground)
    boxes = centres[which] + rng.uniform(-1, 1, (n - n_ground, 3)) * np.array([2.0, 1.0, 0.8])
    pts = np.vstack([ground, boxes]).astype(np.float32)
    return pts - pts.mean(0)


def pair(batch: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    pc1 = np.stack([lidar_like(n, rng) for _ in range(batch)])
    pc2 = pc1[:, rng.permutation(n)] + rng.normal(0, 0.05, pc1.shape).astype(np.float32) + np.float32([0.3, 0.1, 0])
    return torch.from_numpy(pc1), torch.from_numpy(pc2.astype(np.float32))


def cdist_chamfer(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. (1) both directions from a dense ``torch.cdist`` matrix (the baseline)."""
    d2 = torch.cdist(pred, target) ** 2
    return (d2.min(2).values.mean(1) + d2.min(1).values.mean(1)).mean()


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def side_by_side(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    for fn in fns.values():
        fn()  # warm-up
    best = {k: float("inf") for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            best[k] = min(best[k], timed(fn))
    return best


def chamfer_step(loss_fn, pc1: torch.Tensor, pc2: torch.Tensor, flow: torch.Tensor):
    def run():
        f = flow.clone().requires_grad_()
        loss = loss_fn(pc1 + f, pc2)
        loss.backward()
        return float(loss.detach()), f.grad
    return run


def workload_batch(batch: int, n: int):
    """A batch of ``n``-point pairs of the vs_flower workload's first client (made on first use)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent / "flower"))
    from workload import workload_config

    from fedrsu.data.training.batching import iterate_batches
    from fedrsu.data.training.sources import ensure_synthetic_dataset, load_client_data

    data = workload_config().data
    ensure_synthetic_dataset(data, [data.clients[0]])
    pairs = load_client_data(data, data.clients[0]).train
    return next(iterate_batches(pairs, batch, n, np.random.default_rng(0)))


def training_step(backbone: str, n: int, batch: int, search: str) -> Callable[[], float]:
    """One training step of ``backbone`` ``tiny`` on ``n``-point workload clouds with every CPU search forced
    to ``search``: the same weights, data and sampling draws on every call."""
    torch.manual_seed(0)
    model = build_backbone(backbone, "tiny").train()
    b = workload_batch(batch, n)
    pc1, pc2 = b.pc1, b.pc2
    cfg = LossConfig()

    def run() -> float:
        with ops.cpu_search(search):
            torch.manual_seed(1)  # the random sampling draws
            loss, _ = self_supervised_loss(pc1, pc2, model(pc1, pc2), cfg, None)
            loss.backward()
            model.zero_grad(set_to_none=True)
            return float(loss.detach())
    return run


def crossover(batch: int, reps: int) -> tuple[list[tuple], dict[str, float]]:
    """Training-step ms with open3d's and with the dense searches, per backbone and cloud size (1 thread)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows, out = [], {}
    try:
        for backbone in CROSSOVER_BACKBONES:
            for n in CROSSOVER_POINTS:
                fns = {s: training_step(backbone, n, batch, s) for s in ops.CPU_SEARCHES}
                t = side_by_side(fns, reps)
                rows.append((backbone, n, t["open3d"], t["dense"], t["auto"]))
                out[f"step_{backbone}_{n}_dense_over_open3d"] = round(t["dense"] / t["open3d"], 3)
                out[f"step_{backbone}_{n}_auto_over_open3d"] = round(t["auto"] / t["open3d"], 3)
    finally:
        torch.set_num_threads(threads)
    return rows, out


def print_crossover(rows: list[tuple]) -> None:
    print(f"\ntraining step (tiny, batch 2, 1 thread), ms {'N':>5} {'open3d':>8} {'dense':>8} {'auto':>8} "
          f"{'dense/open3d':>13} {'auto/open3d':>12}")
    for backbone, n, a, b, c in rows:
        print(f"  {backbone:<42} {n:>5} {1e3 * a:>8.1f} {1e3 * b:>8.1f} {1e3 * c:>8.1f} {b / a:>13.3f} {c / a:>12.3f}")
    print(f"  auto: the dense kNN up to {ops.KNN_DENSE_MAX_ENTRIES:,} and the dense ball query up to "
          f"{ops.BALL_DENSE_MAX_ENTRIES:,} query x reference points per cloud")


def search_table(n: int, batch: int, reps: int) -> list[tuple]:
    """Each search a FlowNet3D ``tiny`` step at ``n`` points of the workload's clouds makes (recorded from one
    forward pass and loss), timed with open3d and dense (1 thread): the per-search crossover."""
    model, b = build_backbone("flownet3d", "tiny").train(), workload_batch(batch, n)
    calls: dict[tuple, tuple] = {}
    knn, ball = ops.knn, ops.ball_query

    def rec_knn(q, r, k):
        calls.setdefault(("knn", q.shape[1], r.shape[1], k), (knn, q, r, k))
        return knn(q, r, k)

    def rec_ball(q, r, radius, k):
        calls.setdefault(("ball_query", q.shape[1], r.shape[1], k, radius), (ball, q, r, radius, k))
        return ball(q, r, radius, k)

    ops.knn, ops.ball_query = rec_knn, rec_ball
    try:
        torch.manual_seed(1)
        self_supervised_loss(b.pc1, b.pc2, model(b.pc1, b.pc2), LossConfig(), None)
    finally:
        ops.knn, ops.ball_query = knn, ball
    rows = []
    for key, (fn, *a) in sorted(calls.items(), key=lambda kv: (kv[0][0], kv[0][1] * kv[0][2])):
        forced = {s: (lambda s=s: _forced(s, fn, *a)) for s in ("open3d", "dense")}
        t = side_by_side(forced, reps)
        rows.append((key, t["open3d"], t["dense"], ops.dense_searches_cpu(key[0], key[1], key[2])))
    return rows


def _forced(search: str, fn, *args):
    with ops.cpu_search(search):
        return fn(*args)


def print_search_table(rows: list[tuple]) -> None:
    print(f"\nper search (FlowNet3D tiny step, workload clouds, batch 2, 1 thread), ms: "
          f"{'open3d':>8} {'dense':>8} {'auto picks':>10}")
    for key, a, b, dense in rows:
        label = f"{key[0]} {key[1]} x {key[2]} k {key[3]}" + (f" r {key[4]}" if len(key) > 4 else "")
        print(f"  {label:<68} {1e3 * a:>8.3f} {1e3 * b:>8.3f} {'dense' if dense else 'open3d':>10}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--crossover-only", action="store_true", help="only the dense/open3d training-step table")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    B = args.batch
    print(f"torch threads: {torch.get_num_threads()}; batch {B}; min of {args.reps} runs (ms)")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    print_search_table(search_table(512, B, max(args.reps, 7)))
    torch.set_num_threads(threads)
    cross_rows, cross = crossover(B, args.reps)
    print_crossover(cross_rows)
    if args.crossover_only:
        print(json.dumps({"bench": "ops", "knn_dense_max_entries": ops.KNN_DENSE_MAX_ENTRIES,
                          "ball_dense_max_entries": ops.BALL_DENSE_MAX_ENTRIES, **cross}))
        return
    previous = ops.set_cpu_search("open3d")  # the tables below compare open3d's searches with the brute-force ones

    pc1, pc2 = pair(B, 8192)
    flow = torch.full_like(pc1, 0.1)
    ours, dense = chamfer_step(lambda p, q: chamfer_loss(p, q, variant="bidirectional"), pc1, pc2, flow), \
        chamfer_step(cdist_chamfer, pc1, pc2, flow)
    (v_ours, g_ours), (v_dense, g_dense) = ours(), dense()
    t = side_by_side({"kdtree": ours, "cdist": dense}, args.reps)
    speedup = t["cdist"] / t["kdtree"]
    rel = abs(v_ours - v_dense) / abs(v_dense)
    grad_diff = float((g_ours - g_dense).abs().max())
    print(f"\nChamfer (Eq. 1, both directions) fwd+bwd, N=8192: open3d kNN + gather {1e3 * t['kdtree']:.1f} ms, "
          f"torch.cdist {1e3 * t['cdist']:.1f} ms -> {speedup:.1f}x; loss {v_ours:.6f} vs {v_dense:.6f} "
          f"(rel diff {rel:.1e}), max grad diff {grad_diff:.1e}")

    rows, speed = [], {}
    for n in (2048, 4096, 8192):
        q, r = pair(B, n, seed=n)
        feat = torch.randn(B, n // 4, 64)
        cases = {
            "knn k=16": (lambda: ops.knn(q, r, 16), lambda: _cdist_knn(q, r, 16)),
            "ball r=1.5 k=64": (lambda: ops.ball_query(q, q, 1.5, 64), lambda: _cdist_ball(q, q, 1.5, 64)),
            "fps N->N/2": (lambda: fps.farthest_point_order(q, n // 2), lambda: fps.farthest_point_order_torch(q, n // 2)),
            "3-NN interp N/4->N, 64 ch": (lambda: ops.three_nn_interpolate(q, q[:, : n // 4], feat),
                                          lambda: _cdist_interp(q, q[:, : n // 4], feat)),
        }
        for name, (fast, slow) in cases.items():
            tt = side_by_side({"ours": fast, "dense": slow}, args.reps if n < 8192 else 2)
            rows.append((name, n, tt["ours"], tt["dense"]))
            speed[f"{name.split()[0]}_{n}_speedup"] = round(tt["dense"] / tt["ours"], 1)
    print(f"\n{'op':<27} {'N':>5} {'ours ms':>9} {'dense ms':>9} {'speedup':>8}")
    for name, n, a, b in rows:
        print(f"{name:<27} {n:>5} {1e3 * a:>9.2f} {1e3 * b:>9.2f} {b / a:>8.1f}")
    print(json.dumps({"bench": "ops", "knn_chamfer_speedup": round(speedup, 1), "chamfer_ms": round(1e3 * t["kdtree"], 2),
                      "cdist_chamfer_ms": round(1e3 * t["cdist"], 2), "chamfer_rel_diff": float(f"{rel:.2e}"),
                      "chamfer_max_grad_diff": float(f"{grad_diff:.2e}"), **speed,
                      "knn_dense_max_entries": ops.KNN_DENSE_MAX_ENTRIES,
                      "ball_dense_max_entries": ops.BALL_DENSE_MAX_ENTRIES, **cross}))
    ops.set_cpu_search(previous)


@torch.no_grad()
def _cdist_knn(q: torch.Tensor, r: torch.Tensor, k: int) -> torch.Tensor:
    return torch.cdist(q, r).topk(k, dim=-1, largest=False).indices


@torch.no_grad()
def _cdist_ball(q: torch.Tensor, r: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    n = r.shape[1]
    cand = torch.where(torch.cdist(q, r) < radius, torch.arange(n), n).topk(k, dim=-1, largest=False).values
    return torch.where(cand < n, cand, cand[..., :1])


def _cdist_interp(dst: torch.Tensor, src: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
    nn3 = torch.cdist(dst, src).topk(3, dim=-1, largest=False)
    w = 1.0 / nn3.values.clamp_min(1e-10)
    return ops.interpolate(feat, nn3.indices, w / w.sum(-1, keepdim=True))


if __name__ == "__main__":
    main()
