"""Compressed updates (``fl.compression``): what each codec chain sends and what it costs, on this machine.

1. Codecs: for FlowStep3D ``paper`` and PointPWC-Net ``paper`` weights, a real update (one local epoch of the smoke
   task, ``sweeps/smoke.yaml`` FedAvg with its ``smoke`` preset and that backbone's ``paper`` preset, on its first
   client, from the run's initial weights: the delta ``fl.compression`` compresses) encoded and decoded tensor by
   tensor with each chain: bytes per upload (integer buffers travel as they are), the ratio to float32,
   encode+decode time (median of ``--repeats``), the relative L2 error of the whole update and of its trainable
   weights alone (the normalisation statistics' deltas are far larger), and the codecs' time as a
   share of the local epoch it follows, in wall-clock and in CPU seconds (the latter barely moves when other
   processes load the machine; the issue's goal: under 5 %). The epoch is the client's second fit (the
   first one warms the data and the model); both start from the initial weights.
2. End to end (``--runs``): each trial of ``sweeps/compression.yaml`` (FedAvg uploading float32, bf16, int8,
   top-k 10 % + int8 with error feedback, bucketed QSGD; urban and rural RSUs, a 10 s deadline on the simulated
   clock) run in this process with the grid's preset (``--preset``, default ``smoke``): the final seen epe3d,
   the clients that made the deadline, the uploaded megabytes and the simulated run time, next to float32.

The last line is one JSON object of headline figures.

    python bench/compression.py [--repeats 5] [--epochs 2] [--backbones flowstep3d pointpwc]
                                [--chains none bf16 topk:0.1+int8]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from pathlib import Path

import numpy as np
import torch

from fedrsu.fl.compression import Chain, parse_chain

CHAINS = ["none", "fp16", "bf16", "int8", "int8:channel", "topk:0.1", "topk:0.1+int8", "topk:0.01+int8",
          "qsgd:16", "qsgd:16:512"]
BACKBONES = ["flowstep3d", "pointpwc"]
GOAL_SHARE = 0.05  # the goal: encode+decode under 5 % of a local epoch
MB = 1e6
REPO = Path(__file__).resolve().parents[1]


def smoke_config(backbone: str):
    """The smoke sweep's FedAvg trial (full participation) with ``backbone``'s ``paper`` preset."""
    from fedrsu.runs.grid import load_grid

    overrides = ["fl.algorithm=fedavg", "fl.participation=1.0", f"model.backbone={backbone}", "model.preset=paper"]
    return load_grid("sweeps/smoke.yaml", overrides).trials()[0].config


def local_update(backbone: str, epochs: int) -> tuple[dict[str, np.ndarray], dict, int, dict[str, np.ndarray], set]:
    """(the update of one local epoch on the smoke task's first client, the fastest of ``epochs`` such epochs in
    wall and in CPU seconds, its steps, the other arrays of the upload (integer buffers, which travel as they are),
    the names of the trainable weights (the rest are normalisation statistics))."""
    from fedrsu.data.training.sources import ensure_synthetic_dataset
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.plan import plan_clients
    from fedrsu.rsu.client import RSUClient
    from fedrsu.common.params import trainable_keys
    from fedrsu.sceneflow.model import initial_params

    cfg = smoke_config(backbone)
    algo = build_algorithm(cfg.fl.algorithm)
    spec = plan_clients(cfg, algo).specs[0]
    ensure_synthetic_dataset(cfg.data, [spec.client_id])
    start = initial_params(cfg)
    client = RSUClient(spec, cfg, algo)
    client.fit(0, start, {})  # warm-up: the first fit loads the data and builds the kernels
    times, cpu = [], []
    for round_idx in range(1, 1 + epochs):  # the fastest epoch: the share of the codecs is not flattered by load
        t0, c0 = time.perf_counter(), time.process_time()
        fit = client.fit(round_idx, start, {})
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    upload, epoch, steps = fit.params, {"wall": min(times), "cpu": min(cpu)}, fit.steps
    floats = {k: np.asarray(v, np.float32) - start[k] for k, v in upload.items()
              if np.issubdtype(np.asarray(v).dtype, np.floating)}
    others = {k: np.asarray(v) for k, v in upload.items() if k not in floats}
    return floats, epoch, steps, others, set(trainable_keys(client.model))


def measure_chain(chain: Chain, update: dict[str, np.ndarray], repeats: int, weights: set) -> dict[str, float]:
    """Bytes, encode+decode seconds (median over ``repeats``) and relative L2 error of ``update`` through ``chain``,
    of all of it and of its ``weights`` (the normalisation statistics' large deltas dominate the former)."""
    times, cpu, nbytes, err2 = [], [], 0, {}
    for rep in range(repeats):
        rng = np.random.default_rng(rep)
        t0, c0 = time.perf_counter(), time.process_time()
        decoded = {k: chain.decode(chain.encode(u, rng)) for k, u in update.items()}
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if rep == 0:
            nbytes = sum(chain.encode(u, np.random.default_rng(0)).nbytes for u in update.values())
            err2 = {k: float(np.sum((decoded[k] - u).astype(np.float64) ** 2)) for k, u in update.items()}
    planned = sum(chain.nbytes_for(u.shape) for u in update.values())
    assert planned == nbytes, f"{chain.name}: nbytes_for says {planned}, the encoding holds {nbytes}"
    norm2 = {k: float(np.sum(u.astype(np.float64) ** 2)) for k, u in update.items()}
    rel = lambda keys: (sum(err2[k] for k in keys) / sum(norm2[k] for k in keys)) ** 0.5  # noqa: E731
    return {"bytes": nbytes, "seconds": statistics.median(times), "cpu": statistics.median(cpu), "rel_l2": rel(update),
            "rel_l2_weights": rel(weights & set(update))}


def codec_section(backbones: list[str], chains: list[Chain], repeats: int, epochs: int) -> dict:
    """Section 1: per backbone and chain, bytes per upload, ratio, encode+decode time, error, share of an epoch."""
    headline: dict = {"chains": [c.name for c in chains], "repeats": repeats, "torch_threads": torch.get_num_threads()}
    best = (0.0, "")
    worst_share = worst_cpu = 0.0
    for backbone in backbones:
        update, epoch, steps, others, weights = local_update(backbone, epochs)
        raw = sum(4 * u.size for u in update.values())
        other = sum(a.nbytes for a in others.values())
        coords = sum(u.size for u in update.values())
        print(f"\n{backbone} paper (torch threads {torch.get_num_threads()}): {len(update)} float tensors, "
              f"{coords:,} coordinates, {raw / MB:.2f} MB as float32"
              + (f" (+ {other} bytes of integer buffers, sent as they are)" if other else "")
              + f"; one local epoch of the smoke task ({steps} steps, fastest of {epochs}): {epoch['wall']:.2f} s, "
              f"{epoch['cpu']:.2f} CPU s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"{'':<16} {'':>10} {'':>7} {'':>8} {'encode+decode':>20} {'share of epoch':>16} {'relative L2':>17}")
        print(f"{'chain':<16} {'MB/upload':>10} {'ratio':>7} {'B/coord':>8} {'ms':>9} {'CPU ms':>10} {'wall':>7} "
              f"{'CPU':>8} {'update':>8} {'weights':>8}")
        key = backbone
        headline[f"{key}_float32_mb"] = round(raw / MB, 3)
        headline[f"{key}_local_epoch_s"] = round(epoch["wall"], 3)
        headline[f"{key}_local_epoch_cpu_s"] = round(epoch["cpu"], 3)
        headline[f"{key}_local_epoch_steps"] = steps
        for chain in chains:
            try:
                m = measure_chain(chain, update, repeats, weights)
            except ValueError as exc:  # e.g. fp16 on a tensor beyond its range: the codec refuses, the row says why
                print(f"{chain.name:<16} refused: {exc}", flush=True)
                headline[f"{key}_{chain.name}"] = {"refused": str(exc)}
                continue
            ratio = (raw + other) / (m["bytes"] + other)  # of the whole upload
            share, share_cpu = m["seconds"] / epoch["wall"], m["cpu"] / epoch["cpu"]
            print(f"{chain.name:<16} {(m['bytes'] + other) / MB:>10.3f} {ratio:>7.2f} {m['bytes'] / coords:>8.3f} "
                  f"{1e3 * m['seconds']:>9.1f} {1e3 * m['cpu']:>10.1f} {100 * share:>6.2f}% {100 * share_cpu:>7.2f}% "
                  f"{m['rel_l2']:>8.4f} {m['rel_l2_weights']:>8.4f}", flush=True)
            headline[f"{key}_{chain.name}"] = {"bytes": m["bytes"] + other, "ratio": round(ratio, 2),
                                               "ms": round(1e3 * m["seconds"], 1), "share_of_epoch": round(share, 4),
                                               "share_of_epoch_cpu": round(share_cpu, 4),
                                               "rel_l2": round(m["rel_l2"], 4),
                                               "rel_l2_weights": round(m["rel_l2_weights"], 4)}
            if chain.codecs:
                worst_share, worst_cpu = max(worst_share, share), max(worst_cpu, share_cpu)
            if ratio > best[0]:
                best = (ratio, chain.name)
    headline["best_ratio"], headline["best_chain"] = round(best[0], 2), best[1]
    headline["max_codec_time_share_of_epoch"] = round(worst_share, 4)
    headline["max_codec_cpu_share_of_epoch"] = round(worst_cpu, 4)
    headline["codec_time_goal_met"] = max(worst_share, worst_cpu) < GOAL_SHARE
    return headline


def runs_section(preset: str) -> dict:
    """Section 2: the compression sweep's trials in this process; the figures of each beside float32's."""
    from fedrsu.common import tracking_schema as S
    from fedrsu.runs.grid import load_grid
    from fedrsu.runs.in_process import in_process_experiment

    grid = load_grid(REPO / "sweeps" / "compression.yaml", preset=preset)
    print(f"\n2. sweeps/compression.yaml end to end in process (preset {preset}, "
          f"{grid.base['fl']['stragglers']['deadline_s']} s deadline)")
    print(f"{'upload':<28} {'seen epe3d (m)':>14} {'arrived/round':>13} {'uploaded MB':>11} {'sim time (s)':>12} "
          f"{'MB vs none':>10}")
    rows = {}
    for trial in grid.trials():
        history = in_process_experiment(trial.config).run()
        evaluated = [m for m in history if S.SEEN_EPE3D in m]
        spec = trial.config.fl.compression.upload + ("+EF" if trial.config.fl.compression.error_feedback else "")
        rows[spec] = {"epe3d": evaluated[-1][S.SEEN_EPE3D],
                      "arrived": statistics.mean(m[S.PARTICIPATION_ARRIVED] for m in history),
                      "mb": sum(m[S.COMM_BYTES_UP] for m in history) / MB,
                      "sim_s": history[-1][S.TIME_SIM_CLOCK_S]}
        base = rows[next(iter(rows))]
        r = rows[spec]
        print(f"{spec:<28} {r['epe3d']:>14.4f} {r['arrived']:>13.1f} {r['mb']:>11.3f} {r['sim_s']:>12.1f} "
              f"{base['mb'] / r['mb']:>9.1f}x", flush=True)
    none = rows.get("none")
    out = {}
    for spec, r in rows.items():
        key = spec.replace(":", "_").replace("+", "_")
        out[f"run_{key}_epe3d"] = round(r["epe3d"], 4)
        if none is not None and spec != "none":
            out[f"run_{key}_epe3d_vs_none"] = round(r["epe3d"] / none["epe3d"], 3)
            out[f"run_{key}_upload_ratio"] = round(none["mb"] / r["mb"], 2)
            out[f"run_{key}_arrived_vs_none"] = round(r["arrived"] / max(none["arrived"], 1e-9), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="encode+decode repeats per chain (the median is reported)")
    ap.add_argument("--epochs", type=int, default=2,
                    help="timed local epochs per backbone (the fastest is the reference)")
    ap.add_argument("--backbones", nargs="+", choices=BACKBONES, default=BACKBONES)
    ap.add_argument("--chains", nargs="+", default=CHAINS, help="codec chains as fl.compression spells them")
    ap.add_argument("--runs", action=argparse.BooleanOptionalAction, default=True,
                    help="section 2: the compression sweep's trials end to end in this process")
    ap.add_argument("--preset", default="smoke", help="section 2: the preset its trials run with")
    args = ap.parse_args()
    try:  # a bad spec fails here, named by parse_chain, before any training
        chains = [parse_chain(spec, "--chains") for spec in args.chains]
    except ValueError as exc:
        ap.error(str(exc))
    headline: dict = {"bench": "compression"}
    headline.update(codec_section(args.backbones, chains, args.repeats, args.epochs))
    if args.runs:
        headline.update(runs_section(args.preset))
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
