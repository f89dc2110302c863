"""Populations of virtual RSUs on the Ray runtime, measured side by side in one run on this machine.

For each population size (1,000 and 10,000 virtual RSUs, ``data.population``; FlowNet3D ``tiny``;
100 clients sampled per round; ``runtime.clients_per_actor: auto``, i.e. one client actor per core
hosting its share of the population), in a fresh child process:

- start-up: from ``ray.init`` until every client actor is ready (the plan of all clients included);
- each round's wall time against the ideal: the sampled clients' own training time (each client's
  ``train_time_s``, measured inside its fit) spread over the cores, plus the aggregation of 100
  uploads (FedAvg's, timed in the child on the same weights);
- how much of the gap is the busiest actor's share: clients stay on the actor that hosts them, so a
  round's sampled clients split unevenly over the actors (the busiest actor's training time against
  the even share);
- peak memory of the whole runtime: the child and every process it started (Ray's GCS, raylet and
  workers), sampled twice a second, as RSS and as PSS (shared pages counted once).

The shards of the clients a round will sample are generated before the clock starts (a client's
shard is made the first time it is needed and cached on its node; here in a 2-process pool), and
that generation is reported on its own: it is a one-off per client, not a round cost.

    python bench/scale.py                      # about 5 minutes on 2 cores
    python bench/scale.py --sizes 1000 --rounds 2
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from multiprocessing import Pool
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from tools.proctree import wait_sampling_memory  # noqa: E402

CORES = os.cpu_count() or 1
SAMPLED = 100


def population_config(count: int, rounds: int, cache: str):
    from fedrsu.config import config_from_dict

    return config_from_dict({
        "data": {"num_points": 256, "cache_dir": cache,
                 "population": {"count": count, "unseen": 3, "train_pairs": 2, "test_pairs": 1, "eval_clients": 20}},
        "model": {"backbone": "flownet3d", "preset": "tiny"}, "train": {"batch_size": 2},
        "fl": {"algorithm": "fedavg", "rounds": rounds, "participation": SAMPLED / count, "eval_every": 100000},
        "eval": {"max_pairs": 1}, "runtime": {"clients_per_actor": "auto", "torch_threads": 1},
    })


def _generate(job: tuple) -> None:
    from fedrsu.data.training.population import ensure_population_shard

    data_cfg, cid, split = job
    ensure_population_shard(data_cfg, cid, split)


def pregenerate(cfg) -> tuple[int, float]:
    """Generate the shards the run will read (the sampled clients' training splits, the evaluated
    clients' test splits); (shards made, seconds)."""
    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.fl.participation import sample_clients
    from fedrsu.fl.plan import plan_clients

    plan = plan_clients(cfg, build_algorithm(cfg.fl.algorithm))
    train = sorted({c for r in range(cfg.fl.rounds) for c in
                    sample_clients(cfg.seed, r, plan.population, cfg.fl.participation)})
    jobs = [(cfg.data, c, "train") for c in train] + [(cfg.data, c, "test") for c in (*plan.seen, *plan.unseen)]
    t0 = time.perf_counter()
    with Pool(CORES) as pool:
        pool.map(_generate, jobs, chunksize=4)
    return len(jobs), time.perf_counter() - t0


def aggregation_seconds(cfg, updates: int = SAMPLED) -> float:
    """FedAvg's aggregation and server step over ``updates`` uploads of the model (median of 3)."""
    import numpy as np

    from fedrsu.fl.algorithms import build_algorithm
    from fedrsu.sceneflow.model import build_model, initial_params
    from fedrsu.common.params import trainable_keys
    from fedrsu.fl.server_opt import ServerOptimizer
    from fedrsu.fl.wire import ClientUpdate

    alg = build_algorithm("fedavg")
    params = initial_params(cfg)
    trainable = set(trainable_keys(build_model(cfg)))
    rng = np.random.default_rng(0)
    ups = [ClientUpdate(f"c{i}", {k: (v + rng.normal(0, 1e-3, v.shape)).astype(v.dtype) for k, v in params.items()},
                        num_samples=2, steps=1, loss=0.0) for i in range(updates)]
    times = []
    for _ in range(3):
        opt = ServerOptimizer(alg.server_opt, params, trainable)
        t0 = time.perf_counter()
        opt.step(params, alg.aggregate(ups, params, frozenset(opt.keys)))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def child(count: int, rounds: int, out: str) -> None:
    """One population size, in this (fresh) process; the report goes to ``out`` as JSON."""
    import ray

    from actors.launch import local_server

    cache = tempfile.mkdtemp(prefix="fedrsu-scale-")
    cfg = population_config(count, rounds, cache)
    shards, gen_s = pregenerate(cfg)
    agg_s = aggregation_seconds(cfg)
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=CORES, include_dashboard=False, object_store_memory=512 * 1024**2,
             log_to_driver=False)
    with local_server(cfg) as exp:
        startup_s = time.perf_counter() - t0
        hosts = len(exp.executor.hosts)
        rows = []
        for _ in range(rounds):
            exp.step()
            rec = exp.last_record
            fit = exp.executor.fit_seconds
            train_s = sum(fit[c] for c in rec.arrived)
            ideal = train_s / CORES + agg_s
            per_host = [0.0] * hosts
            for c in rec.arrived:
                per_host[exp.executor.host_of[c]] += fit[c]
            rows.append({"round": rec.round, "wall_s": rec.duration_s, "ideal_s": ideal, "arrived": len(rec.arrived),
                         "train_s": train_s, "busiest_actor_s": max(per_host)})
    ray.shutdown()
    Path(out).write_text(json.dumps({"count": count, "hosts": hosts, "startup_s": startup_s, "rounds": rows,
                                     "shards": shards, "generate_s": gen_s, "aggregation_s": agg_s}))


def measure(count: int, rounds: int) -> dict:
    """Run :func:`child` in a fresh process and sample the memory of its process tree."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as fh:
        out = fh.name
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen([sys.executable, __file__, "--child", str(count), "--rounds", str(rounds), "--out", out],
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err, peak = wait_sampling_memory(proc)
    if proc.returncode != 0:
        raise RuntimeError(f"population of {count} failed (exit {proc.returncode}):\n{err[-3000:]}")
    report = json.loads(Path(out).read_text())
    return {**report, "peak_rss_mib": peak["rss"], "peak_pss_mib": peak["pss"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.rounds, args.out)
    results = {}
    for n in args.sizes:
        print(f"  population of {n:,}: running ...", flush=True)
        results[n] = measure(n, args.rounds)
    print(f"\nPopulations of virtual RSUs, FedAvg, FlowNet3D tiny, 256 points, {SAMPLED} sampled per round, "
          f"clients_per_actor auto, {CORES} cores, {args.rounds} rounds")
    print(f"  {'population':>10} {'actors':>6} {'start-up s':>10} {'round s':>8} {'ideal s':>8} {'round/ideal':>11} "
          f"{'busiest/even':>12} {'peak RSS GiB':>12} {'peak PSS GiB':>12} {'shards':>6} {'gen s/shard':>11}")
    summary = {}
    for n, r in results.items():
        wall = statistics.mean(x["wall_s"] for x in r["rounds"])
        ideal = statistics.mean(x["ideal_s"] for x in r["rounds"])
        skew = statistics.mean(x["busiest_actor_s"] / (x["train_s"] / r["hosts"]) for x in r["rounds"])
        summary[n] = {"ratio": wall / ideal, "rss": r["peak_rss_mib"] / 1024, "pss": r["peak_pss_mib"] / 1024,
                      "startup": r["startup_s"], "round": wall, "skew": skew}
        print(f"  {n:>10,} {r['hosts']:>6} {r['startup_s']:>10.1f} {wall:>8.2f} {ideal:>8.2f} {wall / ideal:>11.3f} "
              f"{skew:>12.3f} {summary[n]['rss']:>12.2f} {summary[n]['pss']:>12.2f} {r['shards']:>6} "
              f"{r['generate_s'] * CORES / max(1, r['shards']):>11.2f}")
        print("      rounds (wall / ideal s): " + ", ".join(f"{x['wall_s']:.2f}/{x['ideal_s']:.2f}" for x in r["rounds"]))
    out = {"bench": "scale"}
    for n, s in summary.items():
        out.update({f"round_vs_ideal_{n}": round(s["ratio"], 3), f"peak_pss_gib_{n}": round(s["pss"], 2),
                    f"peak_rss_gib_{n}": round(s["rss"], 2), f"startup_s_{n}": round(s["startup"], 1),
                    f"round_s_{n}": round(s["round"], 2), f"busiest_actor_skew_{n}": round(s["skew"], 3)})
    sizes = sorted(summary)
    if len(sizes) > 1:
        a, b = summary[sizes[0]], summary[sizes[-1]]
        out["round_growth"] = round(b["round"] / a["round"], 3)
        out["pss_growth"] = round(b["pss"] / a["pss"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
