"""Backbone throughput and accuracy, side by side in one run.

1. Speed: per backbone and preset, pairs per second for one forward + backward of the
   self-supervised loss at 2048 and 4096 points (batch ``--batch``), the peak memory of that
   step (growth of the peak resident set of a fresh process), and the achieved FLOP rate as a
   share of this machine's fp32 matrix-multiply peak, measured in the same process right after
   the model (best of square 2048/4096 ``torch.mm``). FLOPs are the matmul/conv FLOPs of one
   forward + backward counted by ``torch.utils.flop_counter``, twice: as the published network
   computes them (every 1x1 convolution on every neighbour; the *model* share, the usual
   model-FLOP utilisation) and as fedrsu executes them (first layers evaluated per point and
   gathered, :mod:`fedrsu.sceneflow.backbones.layers`; the *executed* share). The step time is the same
   for both: only the numerator differs. Each configuration runs in its own child process, so
   memory figures do not leak into each other.
2. Accuracy: each backbone trained centrally for ``--train-steps`` steps on synthetic RSU-SF
   training pairs (self-supervised: the paper's loss, or the variants ``--chamfer`` and
   ``--smoothness``, without the multi-modal static weighting), then epe3d on held-out synthetic test
   pairs against the zero-flow and nearest-neighbour baselines on the same sampled points,
   and against the loss's own per-pair optimum (a free flow field optimised on each test
   pair): when that optimum is worse than zero flow, the loss itself, not the backbone,
   limits what self-supervision can reach on the data. Each model's error is split into
   static and moving points (with the flow it predicts on static points), and repeated on
   test clouds drawn 80 % from tracked boxes (the FedRSU reference's test sampler).
   ``--supervised`` adds, per backbone, the same budget trained on the end-point error against
   labels: when even that stays above zero flow, the budget (steps, preset), not the loss,
   is what the short training lacks.

The last line is one JSON object of headline figures.

    python bench/backbones.py [--points 2048 4096] [--batch 2] [--train-steps 300] [--chamfer bidirectional]
                              [--smoothness reference] [--supervised] [--skip-speed] [--skip-train]
                              [--backbones flownet3d] [--train-pairs 24] [--labelled-pairs 250]
                              [--model-options '{"sampling": "fps"}'] [--eval-every 500]
                              [--lr 1e-3] [--lr-schedule cosine]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import get_args, get_type_hints

import numpy as np
import torch

from fedrsu.sceneflow.backbones import backbone_names, backbone_spec, build_backbone
from fedrsu.sceneflow.backbones.layers import use_fused_kernels
from fedrsu.sceneflow.baselines import NearestNeighbourFlow, ZeroFlow
from fedrsu.config import LossConfig
from fedrsu.common.configtools import ConfigError
from fedrsu.data.sim.synthetic import synthesize_pairs
from fedrsu.data.training.batching import collate, iterate_batches, sample_pair
from fedrsu.sceneflow.losses import self_supervised_loss, supervised_epe_loss
from fedrsu.common.tuning.memory import reuse_freed_memory
from fedrsu.fl.metric_sums import MetricSums
from fedrsu.sceneflow.metrics import pair_metrics

TRAIN_CLIENTS = ("dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08", "ips300/PC1")


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def matmul_peak_gflops(reps: int = 5) -> float:
    best = 0.0
    for n in (2048, 4096):
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b
        for _ in range(reps if n == 2048 else 2):
            t0 = time.perf_counter()
            a @ b
            best = max(best, 2 * n**3 / (time.perf_counter() - t0) / 1e9)
    return best


def synthetic_batch(batch: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A LiDAR-like pair (ground + moving boxes, +-40 m, centred) for speed measurements."""
    rng = np.random.default_rng(seed)
    pcs = []
    for _ in range(batch):
        ground = np.c_[rng.uniform(-40, 40, (int(0.6 * n), 2)), rng.normal(0, 0.03, int(0.6 * n))]
        centres = np.c_[rng.uniform(-35, 35, (30, 2)), rng.uniform(0.5, 1.5, 30)]
        boxes = centres[rng.integers(0, 30, n - len(ground))] + rng.uniform(-1, 1, (n - len(ground), 3))
        pts = np.vstack([ground, boxes]).astype(np.float32)
        pcs.append(pts - pts.mean(0))
    pc1 = np.stack(pcs)
    pc2 = pc1[:, rng.permutation(n)] + np.float32([0.4, 0.1, 0.0])
    return torch.from_numpy(pc1), torch.from_numpy(pc2)


def measure_one(name: str, preset: str, n: int, batch: int, reps: int) -> dict:
    """Child process: memory of the first step, FLOPs of one step, best time over ``reps``."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    model = build_backbone(name, preset).train()
    pc1, pc2 = synthetic_batch(batch, n)
    cfg = LossConfig()

    def step() -> None:
        model.zero_grad(set_to_none=True)
        loss, _ = self_supervised_loss(pc1, pc2, model(pc1, pc2), cfg)
        loss.backward()

    rss0 = _status_kb("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak resident set (VmHWM)
        f.write("5")
    step()
    peak_mb = (_status_kb("VmHWM") - rss0) / 1024
    with FlopCounterMode(display=False) as counter:
        step()
    flops = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        use_fused_kernels(model, fused=False)
        step()
        use_fused_kernels(model)
    model_flops = counter.get_total_flops()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        best = min(best, time.perf_counter() - t0)
    return {"time_s": best, "flops": flops, "model_flops": model_flops, "peak_mb": peak_mb,
            "matmul_peak": matmul_peak_gflops()}


def speed_table(points: list[int], batch: int, reps: int, threads: int | None) -> tuple[list[dict], dict]:
    rows, headline = [], {}
    for name in backbone_names():
        for preset in backbone_spec(name).presets:
            for n in points:
                cmd = [sys.executable, __file__, "--child", name, preset, str(n), str(batch), str(reps)]
                if threads:
                    cmd += ["--threads", str(threads)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
                r = json.loads(out)
                rate = {kind: r[field] / r["time_s"] / 1e9 for kind, field in (("model", "model_flops"), ("executed", "flops"))}
                row = {"backbone": name, "preset": preset, "n": n, "pairs_s": batch / r["time_s"], "peak_mb": r["peak_mb"],
                       "model_gflop_step": r["model_flops"] / 1e9, "gflop_step": r["flops"] / 1e9,
                       "model_share": rate["model"] / r["matmul_peak"], "share": rate["executed"] / r["matmul_peak"],
                       "matmul_peak": r["matmul_peak"]}
                rows.append(row)
                print(f"{name:<11} {preset:<6} {n:>5} {row['pairs_s']:>8.2f} {row['peak_mb']:>8.0f} "
                      f"{row['model_gflop_step']:>8.1f} {100 * row['model_share']:>6.1f}% "
                      f"{row['gflop_step']:>8.1f} {100 * row['share']:>6.1f}% {r['matmul_peak']:>7.0f}", flush=True)
                key = f"{name}_{preset}_{n}"
                headline[f"{key}_pairs_s"] = round(row["pairs_s"], 3)
                headline[f"{key}_model_flop_share"] = round(row["model_share"], 3)
                headline[f"{key}_executed_flop_share"] = round(row["share"], 3)
                headline[f"{key}_peak_mb"] = round(row["peak_mb"])
    return rows, headline


def _eval_pairs(pairs, n: int, seed: int, tracked_share: float = 0.0) -> list[dict]:
    return [sample_pair(p, n, np.random.default_rng(seed + i), tracked_share) for i, p in enumerate(pairs)]


@torch.no_grad()
def _epe_split(model: torch.nn.Module, samples: list[dict]) -> dict[str, float]:
    """epe3d over all points, on static and on moving points (|GT| > 5 cm), and the mean
    predicted flow length on static points (spurious motion)."""
    sums, static, moving, spurious = MetricSums(), [], [], []
    model.eval()
    for i in range(0, len(samples), 4):
        batch = collate(samples[i: i + 4])
        pred = model(batch.pc1, batch.pc2)[-1].numpy()
        for b in range(batch.size):
            gt = batch.flow[b].numpy()
            sums.add(pair_metrics(pred[b], gt))
            err, still = np.linalg.norm(pred[b] - gt, axis=-1), np.linalg.norm(gt, axis=-1) <= 0.05
            static.append(err[still])
            moving.append(err[~still])
            spurious.append(np.linalg.norm(pred[b][still], axis=-1))
    cat = lambda xs: float(np.concatenate(xs).mean())  # noqa: E731
    return {"epe3d": sums.means()["epe3d"], "static": cat(static), "moving": cat(moving), "static_pred": cat(spurious)}


def _epe(model: torch.nn.Module, samples: list[dict]) -> float:
    return _epe_split(model, samples)["epe3d"]


def loss_optimum_epe(samples: list[dict], cfg: LossConfig, steps: int = 200, lr: float = 0.02) -> tuple[float, float, float]:
    """Diagnostic: a free per-point flow optimised on each test pair itself (no network).

    Returns (epe3d, mean loss at that optimum, mean loss at the true flow): how far the
    self-supervised loss's own minimum is from the ground truth on this data.
    """
    sums, opt_losses, gt_losses = MetricSums(), [], []
    for i in range(0, len(samples), 4):
        b = collate(samples[i: i + 4])
        flow = torch.zeros_like(b.pc1, requires_grad=True)
        opt = torch.optim.Adam([flow], lr=lr)
        for _ in range(steps):
            loss, _ = self_supervised_loss(b.pc1, b.pc2, [flow], cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            opt_losses.append(float(self_supervised_loss(b.pc1, b.pc2, [flow], cfg)[0]))
            gt_losses.append(float(self_supervised_loss(b.pc1, b.pc2, [b.flow], cfg)[0]))
        for j in range(b.size):
            sums.add(pair_metrics(flow[j].detach().numpy(), b.flow[j].numpy()))
    return sums.means()["epe3d"], float(np.mean(opt_losses)), float(np.mean(gt_losses))


def _train(model: torch.nn.Module, pairs, steps: int, n: int, batch: int, lr: float, loss_of,
           every: int = 0, checkpoint=None, schedule: str = "constant") -> tuple[list[float], float]:
    """``steps`` Adam steps of ``loss_of(batch, predictions)`` over epochs of ``pairs``; (losses, seconds).

    ``schedule`` "cosine" anneals the lr from ``lr`` to 0 over the ``steps`` (one cosine half-period),
    so the last step is taken at a small lr; "constant" keeps ``lr`` (the reference's behaviour:
    its scheduler is re-created every round and never reaches a milestone).
    With ``every`` > 0, ``checkpoint(step)`` runs after every ``every`` steps before the last
    (a held-out evaluation); its time is not counted in the seconds.
    """
    rng = np.random.default_rng(0)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if schedule == "cosine" else None
    losses, t0, paused = [], time.perf_counter(), 0.0
    model.train()
    while len(losses) < steps:
        for b in iterate_batches(pairs, batch, n, rng):
            loss = loss_of(b, model(b.pc1, b.pc2))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if decay is not None:
                decay.step()
            losses.append(float(loss.detach()))
            if len(losses) >= steps:
                break
            if every and checkpoint is not None and len(losses) % every == 0:
                t_pause = time.perf_counter()
                checkpoint(len(losses))
                model.train()
                paused += time.perf_counter() - t_pause
    return losses, time.perf_counter() - t0 - paused


def train_and_evaluate(steps: int, n: int, batch: int, preset: str, lr: float, size: str,
                       cfg: LossConfig | None = None, supervised: bool = False, backbones: list[str] | None = None,
                       train_pairs: int = 24, labelled_pairs: int = 24, options: dict | None = None,
                       eval_every: int = 0, schedule: str = "constant") -> tuple[list[dict], dict]:
    """Central self-supervised training of every backbone (the loss of ``cfg``, without the
    multi-modal static weighting, which FL runs switch on per client), then held-out epe3d.

    With ``supervised``, each backbone is also trained with the same budget on the end-point
    error against labels (labelled pairs of other sequences of the same clients): the upper
    bound that separates what the budget allows from what the self-supervised loss finds.
    ``train_pairs`` and ``labelled_pairs`` are per client (4 clients); ``backbones`` limits the
    run to those names (default: every registered backbone); ``options`` override the preset's
    constructor arguments (``build_backbone``), e.g. FlowNet3D's ``radii``. With ``eval_every``,
    the held-out epe3d is also measured every that many steps (a learning curve, printed and
    kept in the headline as ``<backbone>_<preset>_curve``: [step, epe3d vs zero] pairs).
    ``schedule`` is the lr schedule of :func:`_train` ("constant" or "cosine").
    """
    cfg, names, options = cfg or LossConfig(), backbones or backbone_names(), options or {}
    for name in names:  # a bad preset or option fails here, before the data is built
        build_backbone(name, preset, **options)
    train = [p for c in TRAIN_CLIENTS for p in synthesize_pairs(c, "train", train_pairs, seed=0, size=size)]
    test = [p for c in TRAIN_CLIENTS for p in synthesize_pairs(c, "test", 8, seed=0, size=size)]
    labelled = [p for c in TRAIN_CLIENTS for p in synthesize_pairs(c, "test", labelled_pairs, seed=1, size=size)] if supervised else []
    samples = _eval_pairs(test, n, seed=1000)
    tracked = _eval_pairs(test, n, seed=1000, tracked_share=0.8)  # the FedRSU reference's test sampler
    zero, nearest = _epe(ZeroFlow(), samples), _epe(NearestNeighbourFlow(), samples)
    zero_tracked = _epe(ZeroFlow(), tracked)
    optimum, opt_loss, gt_loss = loss_optimum_epe(samples, cfg)
    print(f"\nloss: Chamfer '{cfg.chamfer}', smoothness '{cfg.smoothness}'; "
          f"training pairs {len(train)}" + (f", labelled {len(labelled)}" if supervised else "") + "; "
          f"held-out synthetic pairs ('{size}'): {len(test)} ({n} points); epe3d of zero flow {zero:.4f} m, "
          f"nearest-neighbour flow {nearest:.4f} m, per-pair loss optimum {optimum:.4f} m "
          f"(loss there {opt_loss:.4f} vs {gt_loss:.4f} at the true flow); with 80 % tracked points "
          f"(the reference's test sampler) zero flow scores {zero_tracked:.4f} m")
    print(f"{'backbone':<11} {'preset':<6} {'training':<10} {'steps':>6} {'train s':>8} {'epe3d':>8} {'vs zero':>8} "
          f"{'static':>7} {'|f| st.':>7} {'moving':>7} {'80% trk':>8} {'vs zero':>8} {'loss 0->end':>16}")
    rows, headline = [], {"zero_flow_epe3d": round(zero, 4), "nearest_neighbour_epe3d": round(nearest, 4),
                          "zero_flow_epe3d_tracked80": round(zero_tracked, 4),
                          "loss_optimum_epe3d": round(optimum, 4), "loss_at_optimum": round(opt_loss, 4),
                          "loss_at_true_flow": round(gt_loss, 4), "chamfer": cfg.chamfer, "smoothness": cfg.smoothness,
                          "train_steps": steps, "train_pairs": len(train), "labelled_pairs": len(labelled),
                          "model_options": options, "lr": lr, "lr_schedule": schedule}
    runs = [("self-sup", train, lambda b, flows: self_supervised_loss(b.pc1, b.pc2, flows, cfg)[0])]
    if supervised:
        runs.append(("supervised", labelled, lambda b, flows: supervised_epe_loss(flows, b.flow, cfg)))
    for name in names:
        for training, pairs, loss_of in runs:
            torch.manual_seed(0)
            model = build_backbone(name, preset, **options)
            curve: list[list[float]] = []

            def checkpoint(step: int) -> None:
                curve.append([step, round(_epe(model, samples) / zero, 3)])
                print(f"  {name} {training} step {step}: held-out epe3d {curve[-1][1]:.3f}x zero flow", flush=True)

            losses, secs = _train(model, pairs, steps, n, batch, lr, loss_of, eval_every, checkpoint, schedule)
            split, epe_tracked = _epe_split(model, samples), _epe(model, tracked)
            epe, ratio, ratio_tracked = split["epe3d"], split["epe3d"] / zero, epe_tracked / zero_tracked
            rows.append({"backbone": name, "training": training, "epe3d": epe, "vs_zero": ratio})
            print(f"{name:<11} {preset:<6} {training:<10} {steps:>6} {secs:>8.1f} {epe:>8.4f} {ratio:>8.2f} "
                  f"{split['static']:>7.3f} {split['static_pred']:>7.3f} {split['moving']:>7.3f} {epe_tracked:>8.4f} "
                  f"{ratio_tracked:>8.2f} {np.mean(losses[:10]):>7.3f}->{np.mean(losses[-10:]):.3f}", flush=True)
            key = f"{name}_{preset}" + ("_supervised" if training == "supervised" else "")
            headline[f"{key}_epe3d"] = round(epe, 4)
            headline[f"{key}_epe_vs_zero"] = round(ratio, 3)
            headline[f"{key}_epe_vs_zero_tracked80"] = round(ratio_tracked, 3)
            headline[f"{key}_static_pred_m"] = round(split["static_pred"], 3)
            if eval_every:
                headline[f"{key}_curve"] = curve + [[steps, round(ratio, 3)]]
    return rows, headline


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"needs a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"needs at least 1, got {value}")
    return value


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc}): {text!r}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"needs a JSON object of constructor arguments, got {text!r}")
    return value


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, nargs="+", default=[2048, 4096])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--train-points", type=int, default=2048)
    ap.add_argument("--train-batch", type=int, default=4)
    ap.add_argument("--train-preset", default="tiny")
    ap.add_argument("--train-size", default="small", help="synthetic RSU-SF size preset")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                    help="lr over the training: constant, or cosine-annealed to 0 at the last step")
    for variant in ("chamfer", "smoothness"):  # the choices are LossConfig's own
        ap.add_argument(f"--{variant}", default=getattr(LossConfig(), variant),
                        choices=get_args(get_type_hints(LossConfig)[variant]),
                        help=f"{variant} variant of the training loss (loss.{variant})")
    ap.add_argument("--supervised", action="store_true",
                    help="also train each backbone on labelled pairs with the same budget (upper bound)")
    ap.add_argument("--train-pairs", type=_positive, default=24, help="self-supervised training pairs per client (4 clients)")
    ap.add_argument("--labelled-pairs", type=_positive, default=24, help="labelled pairs per client for --supervised")
    ap.add_argument("--backbones", nargs="+", choices=backbone_names(), default=None,
                    help="train only these backbones (default: all)")
    ap.add_argument("--model-options", type=_json_object, default={},
                    help='JSON constructor overrides of the trained preset, e.g. \'{"radii": [2, 4, 8, 16]}\'')
    ap.add_argument("--eval-every", type=_positive, default=0,
                    help="also measure held-out epe3d every N training steps (a learning curve)")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--child", nargs=5, metavar=("NAME", "PRESET", "N", "BATCH", "REPS"))
    args = ap.parse_args()
    reuse_freed_memory()  # the heap policy of fedrsu's client actors (fedrsu.common.tuning.memory)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:
        name, preset, n, batch, reps = args.child
        print(json.dumps(measure_one(name, preset, int(n), int(batch), int(reps))))
        return
    headline: dict = {"bench": "backbones", "threads": torch.get_num_threads(), "batch": args.batch}
    if not args.skip_speed:
        print(f"forward+backward of the loss, batch {args.batch}, torch threads {torch.get_num_threads()}, best of {args.reps}")
        print(f"{'':<11} {'':<6} {'':>5} {'':>8} {'':>8} {'model FLOPs':>15} {'executed FLOPs':>15}")
        print(f"{'backbone':<11} {'preset':<6} {'N':>5} {'pairs/s':>8} {'peak MB':>8} {'GFLOP':>8} {'share':>6} "
              f"{'GFLOP':>8} {'share':>6} {'peak GF':>7}")
        rows, h = speed_table(args.points, args.batch, args.reps, args.threads)
        headline["matmul_peak_gflops"] = round(max(r["matmul_peak"] for r in rows), 1)
        headline.update(h)
    if not args.skip_train:
        try:
            _, h = train_and_evaluate(args.train_steps, args.train_points, args.train_batch, args.train_preset, args.lr,
                                      args.train_size, LossConfig(chamfer=args.chamfer, smoothness=args.smoothness),
                                      args.supervised, args.backbones, args.train_pairs, args.labelled_pairs,
                                      args.model_options, args.eval_every, args.lr_schedule)
        except ConfigError as exc:  # a bad preset or --model-options, raised before any data is built
            ap.error(str(exc))
        headline.update(h)
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
