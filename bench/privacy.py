"""What ``fl.privacy`` costs and what it does to accuracy, on the smoke workload (sweeps/smoke.yaml).

1. Secure aggregation against plain FedAvg at 17 clients (the RSUs of RSU-SF, the smoke data, FlowNet3D
   ``tiny``), clients in this process: round time and bytes (weights, uploads and the protocol's extra
   stages). The rounds alternate between the two runs, the figure is the median ratio.
   Goals: at most 1.5x the round time and 1.2x the bytes.
2. Growth from 17 to 200 clients: the protocol through the real round loop on quadratic clients with the
   tiny model's number of weights (so the round is the protocol, not training; 200 LiDAR clients do not
   train on two cores in bench time), 5 % of the clients dropping after sharing their keys: the protocol's
   seconds (every client's stages, sequential here, and the server's unmasking) and the bytes ratio.
3. Final epe3d of the smoke sweep's FedAvg run (5 clients, 3 rounds, full participation) under central DP
   for a few target epsilons (the noise multiplier derived, delta 1e-5), next to no DP and to clipping alone
   (null in the JSON: the model diverged and scored no finite epe3d).

    python bench/privacy.py            # about 5 minutes on 2 cores
    python bench/privacy.py --quick    # 2 rounds, 17 -> 100 clients, two epsilons

Prints a table, then (last line) one JSON object of the headline figures.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
SECAGG = {"secagg": {"enabled": True}}
# the parameters' clip ~ the norm of one round's parameter change of FlowNet3D tiny here (0.22-0.23); the buffers'
# (BatchNorm statistics, whose change is 20-100 in norm) far below it: at 100 their noise drives running
# variances to zero and the model diverges even at epsilon 1e4, at 1 they settle over the rounds
CLIP, BUFFER_CLIP = 0.25, 1.0


def smoke_config(**overrides):
    """The smoke sweep's FedAvg trial (full participation), with dotted-key overrides."""
    from fedrsu.runs.grid import load_grid

    trial = next(t for t in load_grid(REPO / "sweeps" / "smoke.yaml").trials()
                 if t.axes == {"fl.algorithm": "fedavg", "fl.participation": 1.0})
    return trial.config.with_overrides({"runtime.torch_threads": 1, **overrides})


def round_bytes(m) -> float:
    from fedrsu.common import tracking_schema as S

    return sum(float(m.get(k, 0.0)) for k in (S.COMM_BYTES_UP, S.COMM_BYTES_DOWN, S.COMM_PRIVACY_BYTES_UP,
                                              S.COMM_PRIVACY_BYTES_DOWN))


def secagg_vs_plain(rounds: int) -> dict[str, float]:
    from fedrsu.common import tracking_schema as S
    from fedrsu.catalog import RSU_CLIENTS
    from fedrsu.runs.in_process import in_process_experiment

    over = {"data.clients": list(RSU_CLIENTS), "data.unseen_clients": [], "fl.rounds": rounds, "fl.eval_every": 1000}
    runs = {"plain": in_process_experiment(smoke_config(**over)),
            "secagg": in_process_experiment(smoke_config(**over, **{"fl.privacy.secagg.enabled": True}))}
    rows: dict[str, list[dict]] = {k: [] for k in runs}
    for _ in range(rounds):  # alternate, so both see the same machine load
        for name, exp in runs.items():
            rec = exp.step()
            rows[name].append(rec)
    for exp in runs.values():
        exp.close()
    t = {k: [m[S.TIME_ROUND_S] for m in v] for k, v in rows.items()}
    b = {k: [round_bytes(m) for m in v] for k, v in rows.items()}
    return {"clients": len(RSU_CLIENTS), "plain_round_s": statistics.median(t["plain"]),
            "secagg_round_s": statistics.median(t["secagg"]),
            "time_ratio": statistics.median(s / p for s, p in zip(t["secagg"], t["plain"])),
            "plain_bytes": statistics.median(b["plain"]), "secagg_bytes": statistics.median(b["secagg"]),
            "bytes_ratio": statistics.median(s / p for s, p in zip(b["secagg"], b["plain"])),
            "protocol_s": statistics.median(m[S.TIME_PRIVACY_S] for m in rows["secagg"])}


def tiny_model_size() -> int:
    import numpy as np

    from fedrsu.sceneflow.model import initial_params

    return int(sum(v.size for v in initial_params(smoke_config()).values() if np.issubdtype(v.dtype, np.floating)))


class Dropping:
    """An in-process executor whose given clients fail after training (their masked input never arrives)."""

    def __init__(self, inner, drop: set[str]):
        self.inner, self.drop = inner, drop

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def fit(self, round_idx, client_ids, distribution, max_steps):
        from fedrsu.fl.wire import ClientFailure, FailureCause

        out = self.inner.fit(round_idx, client_ids, distribution, max_steps)
        return {c: ClientFailure(c, "actor died: bench", FailureCause.FAULT) if c in self.drop else u for c, u in out.items()}


def protocol_growth(ns: tuple[int, ...], dim: int, rounds: int = 3) -> list[dict[str, float]]:
    import numpy as np

    from fedrsu.common import tracking_schema as S
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.config import TrainConfig
    from fedrsu.config.privacy import PrivacyConfig, SecAggConfig
    from fedrsu.fl.privacy.server import PrivateAggregation
    from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask
    from fedrsu.fl.round import run_round

    out = []
    for n in ns:
        rng = np.random.default_rng(n)
        ids = [f"pop/{i:05d}" for i in range(n)]
        drop = set(ids[:: max(1, round(1 / 0.05))][: math.ceil(0.05 * n)])
        tasks = {c: QuadraticTask(rng.uniform(0.5, 2, dim), rng.normal(0, 1, dim), steps_per_epoch=1) for c in ids}
        runs = {}
        for name, cfg in (("plain", None), ("secagg", PrivacyConfig(secagg=SecAggConfig(enabled=True)))):
            fed = QuadraticFederation(tasks, build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=0.1))
            runs[name] = (fed, Dropping(fed.executor, drop), None if cfg is None else PrivateAggregation(cfg, n, 1.0, rounds, 0))
        recs: dict[str, list] = {k: [] for k in runs}
        for _ in range(rounds):  # alternate, so both see the same machine load
            for name, (fed, ex, mech) in runs.items():
                recs[name].append(run_round(fed.state, fed.algorithm, ex, ids, seed=0, participation=1.0, protocol=mech))
        tp, ts = (statistics.median(r.duration_s for r in recs[k]) for k in ("plain", "secagg"))
        extra = statistics.median(s.duration_s - p.duration_s for s, p in zip(recs["secagg"], recs["plain"]))
        bp, bs = (round_bytes(recs[k][-1].metrics()) for k in ("plain", "secagg"))
        out.append({"clients": n, "dropped": len(drop), "plain_round_s": tp, "secagg_round_s": ts,
                    "overhead_s": extra, "overhead_per_client_s": extra / n,
                    "protocol_s": statistics.median(r.metrics()[S.TIME_PRIVACY_S] for r in recs["secagg"]),
                    "bytes_ratio": bs / bp, "plain_bytes": bp, "secagg_bytes": bs})
    return out


def epsilon_sweep(epsilons: tuple[float, ...]) -> list[dict[str, float]]:
    from fedrsu.common import tracking_schema as S
    from fedrsu.runs.in_process import in_process_experiment

    settings = [("no DP", {}), ("clip only (z = 0)", {"noise_multiplier": 0.0})]
    settings += [(f"eps {e:g}", {"target_epsilon": float(e)}) for e in epsilons]
    out = []
    for label, dp in settings:
        over = {"fl.eval_every": 1000}
        if dp:
            over.update({"fl.privacy.dp.mode": "central", "fl.privacy.dp.clip_norm": CLIP,
                         "fl.privacy.dp.buffer_clip_norm": BUFFER_CLIP,
                         "fl.privacy.dp.seeded_noise": True,  # reproducible figures (a bench, not a private run)
                         **{f"fl.privacy.dp.{k}": v for k, v in dp.items()}})
        exp = in_process_experiment(smoke_config(**over))
        t0 = time.perf_counter()
        hist = exp.run()
        exp.close()
        last = hist[-1]
        out.append({"setting": label, "epsilon": last.get(S.PRIVACY_EPSILON, math.nan),
                    "noise_multiplier": getattr(exp.protocol, "noise_multiplier", 0.0),
                    # a diverged model scores no finite epe3d (the metric is left out): NaN here
                    "seen_epe3d": last.get(S.SEEN_EPE3D, math.nan), "unseen_epe3d": last.get(S.UNSEEN_EPE3D, math.nan),
                    "zero_flow_seen_epe3d": last.get(S.zero_flow_metric(S.SEEN, "epe3d"), math.nan),
                    "run_s": time.perf_counter() - t0})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, clients and epsilons")
    args = ap.parse_args()
    rounds = 2 if args.quick else 6
    print(f"load average before the bench: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (timings are wall-clock)")
    ns = (17, 50, 100) if args.quick else (17, 50, 100, 200)
    epsilons = (100.0, 1000.0) if args.quick else (10.0, 100.0, 1000.0)

    one = secagg_vs_plain(rounds)
    print(f"\n1. secure aggregation vs plain FedAvg, {one['clients']} clients, smoke data, FlowNet3D tiny, in process "
          f"(median of {rounds} alternating rounds)")
    print(f"   {'':<22}{'round s':>10}{'MB / round':>12}")
    print(f"   {'plain':<22}{one['plain_round_s']:>10.2f}{one['plain_bytes'] / 1e6:>12.2f}")
    print(f"   {'secure aggregation':<22}{one['secagg_round_s']:>10.2f}{one['secagg_bytes'] / 1e6:>12.2f}"
          f"   (extra stages and unmasking: {one['protocol_s']:.2f} s)")
    print(f"   ratio: time {one['time_ratio']:.3f}x (goal <= 1.5), bytes {one['bytes_ratio']:.3f}x (goal <= 1.2)")

    dim = tiny_model_size()
    grow = protocol_growth(ns, dim)
    print(f"\n2. the protocol from {ns[0]} to {ns[-1]} clients ({dim} weights each, 5 % dropping after sharing keys; "
          "quadratic clients, in process: every client's work runs one after the other; median of 3 rounds)")
    print(f"   {'clients':>8}{'dropped':>9}{'plain s':>9}{'secagg s':>10}{'extra s':>9}{'extra s/client':>16}"
          f"{'bytes ratio':>13}")
    for g in grow:
        print(f"   {g['clients']:>8}{g['dropped']:>9}{g['plain_round_s']:>9.2f}{g['secagg_round_s']:>10.2f}"
              f"{g['overhead_s']:>9.2f}{g['overhead_per_client_s']:>16.4f}{g['bytes_ratio']:>13.3f}")

    sweep = epsilon_sweep(epsilons)
    print(f"\n3. central DP on the smoke FedAvg run (5 clients, 3 rounds, clip {CLIP:g} / buffers {BUFFER_CLIP:g}, "
          "delta 1e-5)")
    print(f"   {'setting':<20}{'epsilon':>9}{'z':>8}{'seen epe3d':>12}{'unseen epe3d':>14}")
    for r in sweep:
        print(f"   {r['setting']:<20}{r['epsilon']:>9.3g}{r['noise_multiplier']:>8.3g}{r['seen_epe3d']:>12.4f}"
              f"{r['unseen_epe3d']:>14.4f}")
    print(f"   (zero flow on the seen clients: {sweep[0]['zero_flow_seen_epe3d']:.4f}; nan: the model diverged, "
          "no finite epe3d. Client-level DP over 5 clients: the noise on the mean is z * C / 5 per weight)")

    head = {"bench": "privacy", "secagg_time_ratio_17": round(one["time_ratio"], 3),
            "secagg_bytes_ratio_17": round(one["bytes_ratio"], 3), "plain_round_s_17": round(one["plain_round_s"], 3),
            "secagg_round_s_17": round(one["secagg_round_s"], 3)}
    for g in grow:
        head[f"protocol_extra_s_{g['clients']}"] = round(g["overhead_s"], 3)
        head[f"protocol_bytes_ratio_{g['clients']}"] = round(g["bytes_ratio"], 4)
    for r in sweep:
        key = {"no DP": "no_dp", "clip only (z = 0)": "clip_only"}.get(r["setting"], r["setting"].replace(" ", "_"))
        head[f"seen_epe3d_{key}"] = None if math.isnan(r["seen_epe3d"]) else round(r["seen_epe3d"], 4)
    print(json.dumps(head))


if __name__ == "__main__":
    main()
