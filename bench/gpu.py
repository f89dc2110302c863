"""Device check of fedrsu on one GPU (or this machine's CPU), in process, in four sections.

1. ops: kNN (k=16), ball query (r=1.5, k=64), farthest-point sampling (N -> N/2; every CUDA
   backend) and the Chamfer loss forward + backward at ``--ops-points`` on the device against
   the same ops on the host CPU (equal indices / close values), with times and speedups. With
   ``--device cpu`` the "device" side is the GPU code path (dense torch search, torch FPS loop)
   run on CPU tensors.
2. backbones: every backbone's preset (``paper``) at ``--points``, fp32 and bf16 (autocast on
   the forward, the paper's loss in fp32), at ``--batches``: training pairs/s and peak device
   memory; a batch that runs out of memory ends that row (said so). Goal: FlowStep3D ``paper``
   bf16 at >= 150 pairs/s.
3. fl: every algorithm for one round with the paper's 17 RSU clients sharing the device
   through the in-process executor (``runtime.device``, ``train.precision``), on tiny carried
   synthetic shards: startup, round and evaluation wall time, the loss, seen epe3d.
4. central: ``--central-s`` seconds of central training of a backbone on synthetic pairs; the
   held-out epe3d (all and moving points) against zero flow as a curve.

Runs without Ray, MLflow or open3d (the GPU node has none): the synthetic shards are made
beforehand where open3d is (``--make-data``, also done on the fly when they are missing and
open3d is here) and carried (``bench/gpu_data.py``). Last line: one JSON object.

    python bench/gpu.py --make-data                       # here, once
    PYTHONPATH=. python bench/gpu.py                      # on the GPU node (< 8 min on one H100)
    PYTHONPATH=. python bench/gpu.py --device cpu --batches 2 --steps 1 --central-s 60
    PYTHONPATH=. python bench/gpu.py --quick --device cpu # seconds: what tests/test_bench_gpu.py runs
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import gpu_data  # noqa: E402  (bench/ is sys.path[0] when run as a script)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from fedrsu.sceneflow import fps, ops
from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithms import algorithm_names  # noqa: E402
from fedrsu.sceneflow.backbones import backbone_names, build_backbone  # noqa: E402
from fedrsu.catalog import SEEN_RSU_CLIENTS, UNSEEN_RSU_CLIENTS, client_info  # noqa: E402
from fedrsu.config import LossConfig, config_from_dict  # noqa: E402
from fedrsu.data.shards import read_shard, shard_path  # noqa: E402
from fedrsu.data.training.batching import collate, iterate_batches, sample_pair  # noqa: E402
from fedrsu.runs.in_process import in_process_experiment  # noqa: E402
from fedrsu.sceneflow.losses import chamfer_loss, self_supervised_loss  # noqa: E402
from fedrsu.fl.metric_sums import MetricSums  # noqa: E402
from fedrsu.sceneflow.metrics import pair_metrics  # noqa: E402

SECTIONS = ("ops", "backbones", "fl", "central")
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
GOAL_PAIRS_S = 150.0  # FlowStep3D paper, 4096 points, bf16, one H100 (issue 17)


# ------------------------------------------------------------------------------ helpers

def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_ms(fn: Callable[[], Any], device: torch.device, reps: int, warmup: int = 1) -> float:
    """Minimum wall time of ``fn`` over ``reps`` runs after ``warmup`` runs, in ms."""
    for _ in range(warmup):
        fn()
    sync(device)
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def peak_mib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def autocast(device: torch.device, precision: str):
    dtype = PRECISIONS[precision]
    return contextlib.nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def lidar_pair(batch: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """LiDAR-like clouds (60 % ground, 30 boxes, +-40 m, centred) and a shifted, re-sampled pc2."""
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(batch):
        n_ground = int(0.6 * n)
        ground = np.c_[rng.uniform(-40, 40, (n_ground, 2)), rng.normal(0, 0.03, n_ground)]
        centres = np.c_[rng.uniform(-35, 35, (30, 2)), rng.uniform(0.5, 1.5, 30)]
        boxes = centres[rng.integers(0, 30, n - n_ground)] + rng.uniform(-1, 1, (n - n_ground, 3)) * [2.0, 1.0, 0.8]
        pts = np.vstack([ground, boxes]).astype(np.float32)
        clouds.append(pts - pts.mean(0))
    pc1 = np.stack(clouds)
    pc2 = pc1[:, rng.permutation(n)] + rng.normal(0, 0.05, pc1.shape).astype(np.float32) + np.float32([0.3, 0.1, 0.0])
    return torch.from_numpy(pc1), torch.from_numpy(pc2.astype(np.float32))


def fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return format(v, spec) if isinstance(v, (int, float)) else str(v)


def finite(v: Any) -> Any:
    """``v`` with NaN / inf replaced by None, recursively: the JSON line stays strict JSON."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    return v


def progress(text: str) -> None:
    """A line on stderr while a section runs (its table comes at the end, on stdout)."""
    print(f"  .. {text}", file=sys.stderr, flush=True)


def table(title: str, header: list[str], rows: list[list[Any]]) -> None:
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    print(f"\n== {title}")
    for j, r in enumerate(cells):
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
        if j == 0:
            print("  ".join("-" * w for w in widths))
    sys.stdout.flush()


# ------------------------------------------------------------------------------ 1. ops

@contextlib.contextmanager
def dense_cpu_search():
    """The GPU code path on CPU tensors: ops' dense torch search instead of open3d."""
    with ops.cpu_search("dense"):
        yield


def _sq(pc: torch.Tensor, q: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return ((ops.gather(pc, idx) - q.unsqueeze(2)) ** 2).sum(-1)


def ops_section(device: torch.device, n: int, batch: int, reps: int) -> tuple[dict, bool]:
    on_gpu = device.type == "cuda"
    pc1, pc2 = lidar_pair(batch, n, seed=1)
    d1, d2 = pc1.to(device), pc2.to(device)
    centres = n // 4
    dev_ctx = contextlib.nullcontext if on_gpu else dense_cpu_search
    rows, out, ok_all = [], {}, True
    cpu_name = ops.cpu_search_backend()

    def row(name: str, host_fn, dev_fn, check: Callable[[Any, Any], tuple[bool, str]], backend: str) -> None:
        nonlocal ok_all
        host_res = host_fn()
        with dev_ctx():
            try:
                dev_res = dev_fn()
            except Exception as exc:  # noqa: BLE001 -- e.g. an FPS backend this machine lacks
                rows.append([name, backend, fmt(None), fmt(None), "-", f"unavailable: {type(exc).__name__}: {str(exc)[:80]}"])
                return
            dev_ms = best_ms(dev_fn, device, reps)
        host_ms = best_ms(host_fn, torch.device("cpu"), reps)
        ok, note = check(host_res, dev_res)
        ok_all &= ok
        key = name.split()[0].lower() + ("" if backend in ("dense", "default") else "_" + backend.replace("-", "_"))
        out[f"ops_{key}_cpu_ms"], out[f"ops_{key}_device_ms"] = round(host_ms, 3), round(dev_ms, 3)
        out[f"ops_{key}_speedup"] = round(host_ms / dev_ms, 2)
        rows.append([name, backend, fmt(host_ms, ".2f"), fmt(dev_ms, ".2f"), fmt(host_ms / dev_ms, ".1f"),
                     ("ok " if ok else "FAIL ") + note])

    def knn_check(h, d):
        d = d.cpu()
        dh, dd = _sq(pc2, pc1, h), _sq(pc2, pc1, d)
        gap = float((dh - dd).abs().max())
        agree = float((h == d).float().mean())
        return bool(torch.allclose(dh, dd, rtol=1e-5, atol=1e-6)), f"max |d2 diff| {gap:.1e}, same indices {100 * agree:.3f}%"

    def exact(h, d):
        d = d.cpu()
        bad = int((h != d).sum())
        return bad == 0, "identical indices" if bad == 0 else f"{bad} of {h.numel()} indices differ"

    knn_dev = (lambda: ops.knn(d1, d2, 16)) if on_gpu else (lambda: ops.knn_dense(d1, d2, 16))
    row(f"kNN k=16 {n}->{n}", lambda: ops.knn(pc1, pc2, 16), knn_dev, knn_check, "dense")
    bq_dev = (lambda: ops.ball_query(d1[:, :centres], d1, 1.5, 64)) if on_gpu else \
        (lambda: ops.ball_query_dense(d1[:, :centres], d1, 1.5, 64))
    row(f"ball r=1.5 k=64 {centres}->{n}", lambda: ops.ball_query(pc1[:, :centres], pc1, 1.5, 64), bq_dev, exact, "dense")
    if on_gpu:
        for name in fps.FPS_BACKENDS:
            def fps_check(h, d, name=name):
                ok, note = exact(h, d)
                problem = fps.fps_disagreement(name, device)  # clouds full of ties and duplicates
                return ok and problem is None, note + ("; ties and duplicates too" if problem is None else f"; ties: {problem}")

            row(f"FPS {n}->{n // 2}", lambda: fps.farthest_point_order(pc1, n // 2),
                lambda name=name: fps.farthest_point_order(d1, n // 2, backend=name), fps_check, name)
    else:
        row(f"FPS {n}->{n // 2}", lambda: fps.farthest_point_order(pc1, n // 2),
            lambda: fps.farthest_point_order_torch(d1, n // 2), exact, "torch-loop")
    flow = torch.randn(batch, n, 3, generator=torch.Generator().manual_seed(2)) * 0.1

    def chamfer(a, b, f):
        def run():
            g = f.clone().requires_grad_()
            loss = chamfer_loss(a + g, b, variant="bidirectional")
            loss.backward()
            return float(loss.detach()), g.grad
        return run

    def chamfer_check(h, d):
        rel = abs(h[0] - d[0]) / max(abs(h[0]), 1e-12)
        gap = float((h[1] - d[1].cpu()).abs().max())
        scale = float(h[1].abs().max())
        return rel <= 1e-5 and gap <= 1e-4 * scale + 1e-9, f"loss rel diff {rel:.1e}, max |grad diff| {gap:.1e}"

    row(f"Chamfer fwd+bwd {n}", chamfer(pc1, pc2, flow), chamfer(d1, d2, flow.to(device)), chamfer_check, "dense")
    table(f"ops at {n} points, batch {batch}: host CPU ({cpu_name} search, numpy FPS) vs {device} "
          f"(best of {reps}; FPS on CUDA: {fps.fps_backend(device) if on_gpu else 'n/a'})",
          ["op", "device path", "host CPU ms", f"{device.type} ms", "speedup", "check"], rows)
    out["ops_check_passed"] = ok_all
    return out, ok_all


# ------------------------------------------------------------------------------ 2. backbones

def train_speed(name: str, preset: str, points: int, batch: int, precision: str, device: torch.device,
                steps: int, warmup: int) -> dict:
    """Training pairs/s (forward under autocast, the paper's loss in fp32, Adam) and peak memory;
    ``{"oom": message}`` when the device runs out of memory."""
    reset_peak(device)
    try:
        torch.manual_seed(0)
        model = build_backbone(name, preset).to(device).train()
        opt = torch.optim.Adam(model.parameters(), lr=4e-4, **({"fused": True} if device.type == "cuda" else {}))
        scaler = torch.amp.GradScaler(device.type, enabled=precision == "fp16")
        pc1, pc2 = (t.to(device) for t in lidar_pair(batch, points, seed=3))
        cfg = LossConfig()
        losses: list[torch.Tensor] = []

        def step() -> None:
            with autocast(device, precision):
                flows = model(pc1, pc2)
            loss, _ = self_supervised_loss(pc1, pc2, [f.float() for f in flows], cfg)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            losses.append(loss.detach())

        for _ in range(warmup):
            step()
        sync(device)
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        sync(device)
        secs = time.perf_counter() - t0
        return {"pairs_s": batch * steps / secs, "step_ms": 1e3 * secs / steps, "peak_mib": peak_mib(device),
                "loss": float(losses[-1])}
    except torch.cuda.OutOfMemoryError as exc:  # the frame (model, batch) is freed on return
        return {"oom": str(exc).splitlines()[0][:60]}


def backbones_section(device: torch.device, names: list[str], preset: str, points: int, batches: list[int],
                      precisions: list[str], steps: int, warmup: int, until: float = math.inf) -> dict:
    rows, out, late = [], {}, []
    for name in names:
        for precision in precisions:
            best = None
            for b in batches:
                if time.perf_counter() > until:
                    late.append(f"{name}/{precision}/b{b}")
                    continue
                r = train_speed(name, preset, points, b, precision, device, steps, warmup)
                progress(f"{name} {preset} {precision} batch {b}: " + (r["oom"] if "oom" in r else f"{r['pairs_s']:.2f} pairs/s"))
                if "oom" in r:
                    rows.append([name, preset, precision, b, "OOM", "-", "-", "-", f"{r['oom']}; larger batches skipped"])
                    out[f"{name}_{preset}_{precision}_b{b}_pairs_per_s"] = "OOM"
                    reset_peak(device)
                    break
                rows.append([name, preset, precision, b, fmt(r["pairs_s"], ".2f"), fmt(r["step_ms"], ".0f"),
                             fmt(r["peak_mib"], ".0f"), fmt(r["loss"], ".3f"), ""])
                out[f"{name}_{preset}_{precision}_b{b}_pairs_per_s"] = round(r["pairs_s"], 3)
                if r["peak_mib"] is not None:
                    out[f"{name}_{preset}_{precision}_b{b}_peak_mib"] = round(r["peak_mib"])
                if best is None or r["pairs_s"] > best[0]:
                    best = (r["pairs_s"], b)
            if best is not None:
                out[f"{name}_{preset}_{precision}_pairs_per_s"] = round(best[0], 3)
                out[f"{name}_{preset}_{precision}_best_batch"] = best[1]
    table(f"backbones at {points} points on {device}: training steps (forward + the paper's loss + backward + Adam), "
          f"{warmup} warm-up + {steps} timed", ["backbone", "preset", "precision", "batch", "pairs/s", "ms/step",
                                               "peak MiB", "loss", "note"], rows)
    if late:
        print(f"backbones: out of time (--deadline-s); not run: {', '.join(late)}")
        out["backbones_not_run"] = late
    got = out.get(f"flowstep3d_{preset}_bf16_pairs_per_s")
    if "flowstep3d" in names and "bf16" in precisions:
        verdict = "met" if isinstance(got, float) and got >= GOAL_PAIRS_S else "NOT met"
        print(f"goal: FlowStep3D {preset} bf16 >= {GOAL_PAIRS_S:.0f} pairs/s at {points} points: {verdict} "
              f"(best {fmt(got, '.1f')} pairs/s at batch {out.get(f'flowstep3d_{preset}_bf16_best_batch', '-')}"
              f"{'' if preset == 'paper' and device.type == 'cuda' else '; the goal is for the paper preset on a GPU'})")
        out["flowstep3d_goal_met"] = verdict == "met"
    return out


# ------------------------------------------------------------------------------ 3. fl

def fl_section(device: torch.device, algorithms: list[str], clients: tuple[str, ...], unseen: tuple[str, ...],
               data_dir: Path, backbone: str, preset: str, points: int, batch: int, precision: str,
               max_steps: int | None, budget_s: float) -> dict:
    rows, out, t_start = [], {"fl_clients": len(clients) + len(unseen)}, time.perf_counter()
    round_s, losses, skipped, gpu_mib = {}, {}, [], []
    for name in algorithms:
        if time.perf_counter() - t_start > budget_s:
            skipped.append(name)
            continue
        cfg = config_from_dict({
            "data": {"source": "shards", "shard_dir": str(gpu_data.size_root(data_dir, gpu_data.FL_SIZE)),
                     "clients": list(clients), "unseen_clients": list(unseen), "num_points": points},
            "model": {"backbone": backbone, "preset": preset},
            "train": {"batch_size": batch, "precision": precision, "max_local_steps": max_steps},
            "fl": {"algorithm": name, "rounds": 1},
            "runtime": {"device": device.type},
            "eval": {"batch_size": 4},
        })
        reset_peak(device)
        t0 = time.perf_counter()
        try:
            exp = in_process_experiment(cfg)
            startup = time.perf_counter() - t0
            m = exp.step()
            exp.close()
        except Exception as exc:  # noqa: BLE001 -- one algorithm failing must not hide the others
            rows.append([name, "-", "-", "-", "-", "-", "-", f"FAILED: {type(exc).__name__}: {str(exc)[:90]}"])
            out[f"fl_{name}_error"] = f"{type(exc).__name__}: {str(exc)[:200]}"
            continue
        loss, epe = m.get(S.TRAIN_LOSS), m.get(S.SEEN_EPE3D)
        progress(f"fl {name}: round {m[S.TIME_ROUND_S]:.1f} s, loss {fmt(loss, '.4f')}")
        round_s[name], losses[name] = round(m[S.TIME_ROUND_S], 3), (round(loss, 4) if loss is not None else None)
        gpu_mib.append(peak_mib(device))
        rows.append([name, fmt(startup, ".2f"), fmt(m[S.TIME_ROUND_S], ".2f"), fmt(m.get(S.TIME_EVAL_S), ".2f"),
                     fmt(loss, ".4f"), fmt(epe, ".4f"), fmt(gpu_mib[-1], ".0f"), ""])
    if skipped:
        print(f"fl: out of time ({budget_s:.0f} s: --fl-budget-s or what --deadline-s left); not run: {', '.join(skipped)}")
    table(f"fl: one round per algorithm, {len(clients)} training + {len(unseen)} unseen clients in process on "
          f"{device} ({backbone} {preset}, {points} points, batch {batch}, {precision}"
          f"{f', <= {max_steps} local steps' if max_steps else ''}; data {gpu_data.FL_SIZE})",
          ["algorithm", "startup s", "round s", "eval s", "train loss", "seen epe3d", "peak MiB", "note"], rows)
    if device.type == "cuda" and gpu_mib and max(gpu_mib) < 1:
        print("fl: no GPU memory was allocated during the rounds: the training code ignored runtime.device=cuda")
    out["fl_peak_mib"] = max((v for v in gpu_mib if v is not None), default=None)
    out.update({"fl_round_s": round_s, "fl_loss": losses, "fl_skipped": skipped,
                "fl_algorithms_ok": len(round_s), "fl_algorithms": len(algorithms)})
    return out


# ------------------------------------------------------------------------------ 4. central

def endless_batches(pairs: list, batch: int, points: int, seed: int = 0) -> Iterator:
    """Epoch after epoch of shuffled training batches."""
    rng = np.random.default_rng(seed)
    while True:
        yield from iterate_batches(pairs, batch, points, rng)


@contextlib.contextmanager
def prefetched(source: Iterator, depth: int = 3):
    """``source`` produced by a background thread ``depth`` items ahead (sampling overlaps the GPU)."""
    q: queue.Queue = queue.Queue(depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in source:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as exc:  # noqa: BLE001 -- handed to the consumer
            q.put(exc)

    def consume() -> Iterator:
        while True:
            item = q.get()
            if isinstance(item, BaseException):
                raise item
            yield item

    worker = threading.Thread(target=produce, daemon=True)
    worker.start()
    try:
        yield consume()
    finally:
        stop.set()
        worker.join(timeout=5)


def _read(data_dir: Path, size: str, clients: tuple[str, ...], split: str) -> list:
    root = gpu_data.size_root(data_dir, size)
    return [p for c in clients if split in gpu_data.splits(c) for p in read_shard(shard_path(root, c, split)).pairs]


@torch.no_grad()
def held_out(model: torch.nn.Module | None, batches: list, device: torch.device, precision: str) -> dict[str, float]:
    """epe3d over all and over moving points (``*_dyn``) of ``model`` (None: zero flow)."""
    sums = MetricSums()
    if model is not None:
        model.eval()
    for b in batches:
        if model is None:
            pred = torch.zeros_like(b.flow)
        else:
            with autocast(device, precision):
                pred = model(b.pc1, b.pc2)[-1]
        pred, gt = pred.float().cpu().numpy(), b.flow.cpu().numpy()
        for i in range(len(gt)):
            sums.add(pair_metrics(pred[i], gt[i]))
    if model is not None:
        model.train()
    m = sums.means()
    return {"epe3d": m["epe3d"], "epe3d_dyn": m.get("epe3d_dyn", float("nan"))}


def central_section(device: torch.device, data_dir: Path, size: str, clients: tuple[str, ...], backbone: str,
                    preset: str, points: int, batch: int, precision: str, lr: float, budget_s: float,
                    eval_every_s: float) -> dict:
    train = _read(data_dir, size, clients, "train")
    test = _read(data_dir, size, clients, "test")
    samples = [sample_pair(p, points, np.random.default_rng(1000 + i)) for i, p in enumerate(test)]
    batches = [collate(samples[i: i + 4]).to(device) for i in range(0, len(samples), 4)]
    zero = held_out(None, batches, device, precision)
    torch.manual_seed(0)
    model = build_backbone(backbone, preset).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr, **({"fused": True} if device.type == "cuda" else {}))
    scaler = torch.amp.GradScaler(device.type, enabled=precision == "fp16")
    cfg = LossConfig()
    rows, curve, window, steps, pairs, train_s, wait_s = [], [], [], 0, 0, 0.0, 0.0

    def record() -> None:
        e = held_out(model, batches, device, precision)
        loss = float(np.mean(window)) if window else float("nan")
        window.clear()
        curve.append([steps, round(train_s, 1), round(loss, 4), round(e["epe3d"], 4), round(e["epe3d_dyn"], 4)])
        progress(f"central step {steps}: {train_s:.0f} s, epe3d {e['epe3d']:.4f} (zero flow {zero['epe3d']:.4f})")
        rows.append([steps, pairs, fmt(train_s, ".1f"), fmt(loss, ".4f"), fmt(e["epe3d"], ".4f"),
                     fmt(e["epe3d"] / zero["epe3d"], ".3f"), fmt(e["epe3d_dyn"], ".4f"),
                     fmt(e["epe3d_dyn"] / zero["epe3d_dyn"], ".3f")])

    record()
    next_eval = eval_every_s
    with prefetched(endless_batches(train, batch, points)) as source:
        while train_s < budget_s:
            t0 = time.perf_counter()
            b = next(source).to(device)
            t1 = time.perf_counter()
            with autocast(device, precision):
                flows = model(b.pc1, b.pc2)
            loss, _ = self_supervised_loss(b.pc1, b.pc2, [f.float() for f in flows], cfg)
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            window.append(float(loss.detach()))
            steps, pairs = steps + 1, pairs + b.size
            wait_s += t1 - t0
            train_s += time.perf_counter() - t0
            if train_s >= next_eval or train_s >= budget_s:
                record()
                next_eval += eval_every_s
    table(f"central: {backbone} {preset} on {device}, {points} points, batch {batch}, {precision}, Adam lr {lr:g}; "
          f"{len(train)} training pairs, {len(test)} held-out pairs ({size}, {len(clients)} clients); zero flow: "
          f"epe3d {zero['epe3d']:.4f}, moving {zero['epe3d_dyn']:.4f}; train s (without the evaluations) includes "
          f"{wait_s:.1f} s waiting for batches",
          ["step", "pairs", "train s", "train loss", "epe3d", "vs zero", "epe3d moving", "vs zero"], rows)
    last = curve[-1]
    return {"central_backbone": f"{backbone}_{preset}", "central_steps": steps, "central_train_s": round(train_s, 1),
            "central_pairs_per_s": round(pairs / train_s, 2) if train_s else None, "central_wait_s": round(wait_s, 1),
            "central_zero_epe3d": round(zero["epe3d"], 4), "central_zero_epe3d_moving": round(zero["epe3d_dyn"], 4),
            "central_epe3d": last[3], "central_epe3d_moving": last[4],
            "central_epe3d_vs_zero": round(last[3] / zero["epe3d"], 3),
            "central_curve": curve}


# ------------------------------------------------------------------------------ main

def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", choices=("cuda", "cpu"), default=None, help="default: cuda if visible, else cpu")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (seconds on a CPU): the test's run")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    ap.add_argument("--data-dir", type=Path, default=gpu_data.DEFAULT_DIR, help="synthetic shards (bench/gpu_data.py)")
    ap.add_argument("--make-data", action="store_true", help="generate the shards (needs open3d) and exit")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--tf32", action="store_true", help="fp32 matrix products in TF32 (torch's default is full fp32)")
    g = ap.add_argument_group("ops")
    g.add_argument("--ops-points", type=int, default=None, help="default 8192 (quick 512)")
    g.add_argument("--ops-batch", type=int, default=None, help="default 4 (quick 2)")
    g.add_argument("--reps", type=int, default=None, help="timed repetitions, default 3 (quick 1)")
    g = ap.add_argument_group("backbones")
    g.add_argument("--backbones", nargs="+", choices=backbone_names(), default=None)
    g.add_argument("--preset", default=None, help="default paper (quick tiny)")
    g.add_argument("--points", type=int, default=None, help="default 4096 (quick 256)")
    g.add_argument("--batches", type=int, nargs="+", default=None, help="default 4 8 16 32 (quick 2)")
    g.add_argument("--precisions", nargs="+", choices=tuple(PRECISIONS), default=["fp32", "bf16"])
    g.add_argument("--steps", type=int, default=None, help="timed steps per size, default 5 (quick 1)")
    g.add_argument("--warmup", type=int, default=None, help="default 2 (quick 1)")
    g = ap.add_argument_group("fl")
    g.add_argument("--algorithms", nargs="+", default=None, help="default: every registered algorithm")
    g.add_argument("--fl-clients", type=int, default=None, help="training clients, default the 14 seen (quick 2); "
                   "the 3 unseen (quick 1) evaluate")
    g.add_argument("--fl-backbone", default="flowstep3d", choices=backbone_names())
    g.add_argument("--fl-preset", default=None, help="default paper (quick tiny)")
    g.add_argument("--fl-points", type=int, default=None, help="default 2048 (quick 128)")
    g.add_argument("--fl-batch", type=int, default=4)
    g.add_argument("--fl-precision", choices=tuple(PRECISIONS), default="bf16")
    g.add_argument("--fl-steps", type=int, default=None, help="max local steps per client, default 2 (quick 1)")
    g.add_argument("--fl-budget-s", type=float, default=150.0, help="start no algorithm after this many seconds")
    ap.add_argument("--deadline-s", type=float, default=None,
                    help="wall-clock budget of the whole run: later sections shrink or skip to fit, default 450 (quick none)")
    g = ap.add_argument_group("central")
    g.add_argument("--central-s", type=float, default=None, help="training seconds, default 180 (quick 1.5)")
    g.add_argument("--central-every-s", type=float, default=None, help="held-out evaluation interval, default 20 (quick 0.75)")
    g.add_argument("--central-backbone", default="flowstep3d", choices=backbone_names())
    g.add_argument("--central-preset", default=None, help="default paper (quick tiny)")
    g.add_argument("--central-points", type=int, default=None, help="default 4096 (quick 128)")
    g.add_argument("--central-batch", type=int, default=None, help="default 32 (quick 2)")
    g.add_argument("--central-precision", choices=tuple(PRECISIONS), default="bf16")
    g.add_argument("--central-lr", type=float, default=4e-4)
    args = ap.parse_args(argv)
    q = args.quick
    defaults = {"ops_points": (8192, 512), "ops_batch": (4, 2), "reps": (3, 1), "preset": ("paper", "tiny"),
                "points": (4096, 256), "batches": ([4, 8, 16, 32], [2]), "steps": (5, 1), "warmup": (2, 1),
                "fl_clients": (len(SEEN_RSU_CLIENTS), 2), "fl_preset": ("paper", "tiny"), "fl_points": (2048, 128),
                "fl_steps": (2, 1), "central_s": (180.0, 1.5), "central_every_s": (20.0, 0.75),
                "central_preset": ("paper", "tiny"), "central_points": (4096, 128), "central_batch": (32, 2)}
    for key, (full, quick) in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, quick if q else full)
    if q and args.algorithms is None:
        args.algorithms = ["fedavg", "scaffold"]
    args.algorithms = args.algorithms or algorithm_names()
    unknown = sorted(set(args.algorithms) - set(algorithm_names()))
    if unknown:
        ap.error(f"unknown algorithms {unknown}; known: {', '.join(algorithm_names())}")
    args.sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    if set(args.sections) - set(SECTIONS):
        ap.error(f"--sections: unknown {sorted(set(args.sections) - set(SECTIONS))}; known: {', '.join(SECTIONS)}")
    if args.fl_batch < 1 or not 1 <= args.fl_clients <= len(SEEN_RSU_CLIENTS):
        ap.error(f"--fl-batch must be >= 1 and --fl-clients in 1..{len(SEEN_RSU_CLIENTS)}")
    return args


def fl_population(args: argparse.Namespace) -> tuple[tuple[str, ...], tuple[str, ...]]:
    seen = tuple(SEEN_RSU_CLIENTS[: args.fl_clients])
    unseen = tuple(c for c in UNSEEN_RSU_CLIENTS if client_info(c).has_gt)[: 1 if args.quick else None]
    return seen, unseen


def central_data(args: argparse.Namespace) -> tuple[str, tuple[str, ...]]:
    if args.quick:
        return gpu_data.FL_SIZE, ("dair_v2x/yizhuang02",)
    return gpu_data.CENTRAL_SIZE, gpu_data.CENTRAL_CLIENTS


def data_plan(args: argparse.Namespace) -> dict[str, tuple[str, ...]]:
    plan: dict[str, tuple[str, ...]] = {}
    if "fl" in args.sections or args.make_data:
        seen, unseen = fl_population(args)
        plan[gpu_data.FL_SIZE] = seen + unseen
    if "central" in args.sections or args.make_data:
        size, clients = central_data(args)
        plan[size] = tuple(dict.fromkeys(plan.get(size, ()) + clients))
    return plan


def main(argv: list[str] | None = None) -> None:
    args = parse(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.tf32:
        torch.set_float32_matmul_precision("high")
    if args.make_data:
        made = gpu_data.make(args.data_dir, data_plan(args))
        print(f"made {len(made)} shards under {args.data_dir} ({gpu_data.folder_mib(args.data_dir):.1f} MiB in all)")
        print(json.dumps({"bench": "gpu", "made_shards": len(made), "data_mib": round(gpu_data.folder_mib(args.data_dir), 1)}))
        return
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench/gpu.py: --device cuda but torch sees no GPU")
    if not gpu_data.open3d_available():
        ops.set_cpu_search("dense")  # no open3d here (the GPU node): CPU tensors are searched densely
    else:
        ops.set_cpu_search("open3d")  # the ops check compares open3d's CPU search, at every size, with the device's
    t_start = time.perf_counter()
    deadline = t_start + (args.deadline_s if args.deadline_s is not None else (math.inf if args.quick else 450.0))
    reserve_fl = 60.0 if "fl" in args.sections else 0.0  # what later sections keep for themselves
    reserve_central = args.central_s + 20.0 if "central" in args.sections else 0.0
    made = gpu_data.ensure(args.data_dir, data_plan(args))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} torch threads"
    fps_name = fps.fps_backend(device) if device.type == "cuda" else "numpy"
    print(f"device {device} ({name}); torch {torch.__version__}, CUDA {torch.version.cuda}; FPS on CUDA: "
          f"{fps_name if device.type == 'cuda' else 'n/a'}{'' if not fps.fps_fallback_reasons() else f' {fps.fps_fallback_reasons()}'}; "
          f"CPU search: {ops.cpu_search_backend()}; sections {','.join(args.sections)}"
          + (f"; generated {len(made)} shards" if made else ""))
    head: dict[str, Any] = {"bench": "gpu", "device": name, "device_type": device.type, "torch": torch.__version__,
                            "cuda": torch.version.cuda, "fps_backend": fps_name, "cpu_search": ops.cpu_search_backend(),
                            "fps_fallback_reasons": fps.fps_fallback_reasons(), "tf32": args.tf32, "quick": args.quick,
                            "sections": args.sections}
    if "ops" in args.sections:
        h, _ = ops_section(device, args.ops_points, args.ops_batch, args.reps)
        head.update(h)
    if "backbones" in args.sections:
        names = args.backbones or backbone_names()
        head.update(backbones_section(device, names, args.preset, args.points, args.batches, args.precisions,
                                      args.steps, args.warmup, until=deadline - reserve_fl - reserve_central))
    if "fl" in args.sections:
        seen, unseen = fl_population(args)
        head.update(fl_section(device, args.algorithms, seen, unseen, args.data_dir, args.fl_backbone, args.fl_preset,
                               args.fl_points, args.fl_batch, args.fl_precision, args.fl_steps,
                               min(args.fl_budget_s, deadline - time.perf_counter() - reserve_central)))
    if "central" in args.sections:
        size, clients = central_data(args)
        budget = min(args.central_s, deadline - time.perf_counter() - 20.0)
        if budget < min(5.0, args.central_s):
            print(f"\ncentral: skipped, {deadline - time.perf_counter():.0f} s left of --deadline-s")
            head["central_skipped"] = True
        else:
            head.update(central_section(device, args.data_dir, size, clients, args.central_backbone, args.central_preset,
                                        args.central_points, args.central_batch, args.central_precision,
                                        args.central_lr, budget, args.central_every_s))
    head["elapsed_s"] = round(time.perf_counter() - t_start, 1)
    print(f"\ntotal {head['elapsed_s']:.0f} s")
    print(json.dumps(finite(head), allow_nan=False))


if __name__ == "__main__":
    main()
