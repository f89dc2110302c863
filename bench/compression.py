"""Compressed updates (``fl.compression``): what each codec chain sends and what it costs, on this machine.

1. Codecs: for FlowStep3D ``paper`` and PointPWC-Net ``paper`` weights, a real update (one local epoch of the smoke
   task, ``sweeps/smoke.yaml`` FedAvg with its ``smoke`` preset and that backbone's ``paper`` preset, on its first
   client, from the run's initial weights: the delta ``fl.compression`` compresses) encoded and decoded tensor by
   tensor with each chain: bytes per upload (integer buffers travel as they are), the ratio to float32,
   encode+decode time (median of ``--repeats``), the relative L2 error of the whole update, and that time as a share of the local epoch it follows (the
   issue's goal: under 5 %). The epoch is the client's second fit (the first one warms the data and the model).

The last line is one JSON object of headline figures.

    python bench/compression.py [--repeats 5] [--backbones flowstep3d pointpwc] [--chains none bf16 topk:0.1+int8]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from fedrsu.fl.compression import Chain, parse_chain

CHAINS = ["none", "fp16", "bf16", "int8", "int8:channel", "topk:0.1", "topk:0.1+int8", "topk:0.01+int8",
          "qsgd:16", "qsgd:16:512"]
BACKBONES = ["flowstep3d", "pointpwc"]
GOAL_SHARE = 0.05  # the goal: encode+decode under 5 % of a local epoch
MB = 1e6


def smoke_config(backbone: str):
    """The smoke sweep's FedAvg trial (full participation) with ``backbone``'s ``paper`` preset."""
    from fedrsu.runs.grid import load_grid

    overrides = ["fl.algorithm=fedavg", "fl.participation=1.0", f"model.backbone={backbone}", "model.preset=paper"]
    return load_grid("sweeps/smoke.yaml", overrides).trials()[0].config


def local_update(backbone: str) -> tuple[dict[str, np.ndarray], float, dict[str, np.ndarray]]:
    """(the update of one local epoch on the smoke task's first client, that epoch's seconds, the other arrays
    of the upload: integer buffers, which travel as they are)."""
    from fedrsu.data.training.sources import ensure_synthetic_dataset
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.plan import plan_clients
    from fedrsu.rsu.client import RSUClient
    from fedrsu.sceneflow.model import initial_params

    cfg = smoke_config(backbone)
    algo = build_algorithm(cfg.fl.algorithm)
    spec = plan_clients(cfg, algo).specs[0]
    ensure_synthetic_dataset(cfg.data, [spec.client_id])
    start = initial_params(cfg)
    client = RSUClient(spec, cfg, algo)
    client.fit(0, start, {})  # warm-up: the first fit loads the data and builds the kernels
    t0 = time.perf_counter()
    upload = client.fit(1, start, {}).params
    epoch_s = time.perf_counter() - t0
    floats = {k: (np.asarray(v, np.float32) - start[k]) for k, v in upload.items() if np.issubdtype(np.asarray(v).dtype, np.floating)}
    others = {k: np.asarray(v) for k, v in upload.items() if k not in floats}
    return floats, epoch_s, others


def measure_chain(chain: Chain, update: dict[str, np.ndarray], repeats: int) -> dict[str, float]:
    """Bytes, encode+decode seconds (median over ``repeats``) and relative L2 error of ``update`` through ``chain``."""
    times, nbytes, err2 = [], 0, 0.0
    for rep in range(repeats):
        rng = np.random.default_rng(rep)
        t0 = time.perf_counter()
        decoded = {k: chain.decode(chain.encode(u, rng)) for k, u in update.items()}
        times.append(time.perf_counter() - t0)
        if rep == 0:
            nbytes = sum(chain.encode(u, np.random.default_rng(0)).nbytes for u in update.values())
            err2 = sum(float(np.sum((decoded[k] - u).astype(np.float64) ** 2)) for k, u in update.items())
    planned = sum(chain.nbytes_for(u.shape) for u in update.values())
    assert planned == nbytes, f"{chain.name}: nbytes_for says {planned}, the encoding holds {nbytes}"
    norm2 = sum(float(np.sum(u.astype(np.float64) ** 2)) for u in update.values())
    return {"bytes": nbytes, "seconds": statistics.median(times), "rel_l2": (err2 / norm2) ** 0.5 if norm2 else 0.0}


def codec_section(backbones: list[str], chains: list[Chain], repeats: int) -> dict:
    """Section 1: per backbone and chain, bytes per upload, ratio, encode+decode time, error, share of an epoch."""
    headline: dict = {"chains": [c.name for c in chains], "repeats": repeats, "torch_threads": torch.get_num_threads()}
    best = (0.0, "")
    worst_share = 0.0
    for backbone in backbones:
        update, epoch_s, others = local_update(backbone)
        raw = sum(4 * u.size for u in update.values())
        other = sum(a.nbytes for a in others.values())
        coords = sum(u.size for u in update.values())
        print(f"\n{backbone} paper (torch threads {torch.get_num_threads()}): {len(update)} float tensors, {coords:,} coordinates, {raw / MB:.2f} MB as float32"
              + (f" (+ {other} bytes of integer buffers, sent as they are)" if other else "")
              + f"; one local epoch of the smoke task: {epoch_s:.2f} s")
        print(f"{'chain':<16} {'MB/upload':>10} {'ratio':>7} {'B/coord':>8} {'enc+dec ms':>11} {'of epoch':>9} {'rel L2':>8}")
        key = backbone
        headline[f"{key}_float32_mb"] = round(raw / MB, 3)
        headline[f"{key}_local_epoch_s"] = round(epoch_s, 3)
        for chain in chains:
            try:
                m = measure_chain(chain, update, repeats)
            except ValueError as exc:  # e.g. fp16 on a tensor beyond its range: the codec refuses, the row says why
                print(f"{chain.name:<16} refused: {exc}", flush=True)
                headline[f"{key}_{chain.name}"] = {"refused": str(exc)}
                continue
            ratio, share = (raw + other) / (m["bytes"] + other), m["seconds"] / epoch_s  # of the whole upload
            print(f"{chain.name:<16} {(m['bytes'] + other) / MB:>10.3f} {ratio:>7.2f} {m['bytes'] / coords:>8.3f} "
                  f"{1e3 * m['seconds']:>11.1f} {100 * share:>8.2f}% {m['rel_l2']:>8.4f}", flush=True)
            headline[f"{key}_{chain.name}"] = {"bytes": m["bytes"] + other, "ratio": round(ratio, 2),
                                               "ms": round(1e3 * m["seconds"], 1), "share_of_epoch": round(share, 4),
                                               "rel_l2": round(m["rel_l2"], 4)}
            if chain.codecs:
                worst_share = max(worst_share, share)
            if ratio > best[0]:
                best = (ratio, chain.name)
    headline["best_ratio"], headline["best_chain"] = round(best[0], 2), best[1]
    headline["max_codec_time_share_of_epoch"] = round(worst_share, 4)
    headline["codec_time_goal_met"] = worst_share < GOAL_SHARE
    return headline


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="encode+decode repeats per chain (the median is reported)")
    ap.add_argument("--backbones", nargs="+", choices=BACKBONES, default=BACKBONES)
    ap.add_argument("--chains", nargs="+", default=CHAINS, help="codec chains as fl.compression spells them")
    args = ap.parse_args()
    try:  # a bad spec fails here, named by parse_chain, before any training
        chains = [parse_chain(spec, "--chains") for spec in args.chains]
    except ValueError as exc:
        ap.error(str(exc))
    headline: dict = {"bench": "compression"}
    headline.update(codec_section(args.backbones, chains, args.repeats))
    # Further sections append their headline here (the smoke task end to end per codec).
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
