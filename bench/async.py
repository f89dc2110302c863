"""Asynchronous FL (fl.mode: async): the event loop's speed, how busy it keeps real workers, and time to accuracy.

Three measurements, side by side in one run (the last line is one JSON object of the headline figures):

1. The event clock alone (``fedrsu.fl.asynchronous.AsyncClock``, no training): 10,000 clients of mixed latency
   profiles (urban, rural, jitter, availability), 1,000 in flight; simulated events (starts and finishes) per
   second of this process. Goal: at least 100,000/s.
2. On Ray, 17 clients of the tiny FlowNet3D hosted on one actor per core (``clients_per_actor: auto``), mixed
   latencies: the share of the actors' time spent training over the run (the sum of the fits' own training times
   over actors x wall time), asynchronous (17 in flight, K = 3) against the synchronous round loop on the same
   clients and work. Goal: async at least 0.9.
3. On the smoke task with an urban/rural mix (in process): the simulated time FedBuff (K = 3, 17 in flight) needs to
   reach the best seen epe3d synchronous FedAvg reaches in its rounds, over the simulated time synchronous FedAvg
   took to reach it; below 1 means asynchronous training got there sooner on the clock.

    python bench/async.py            # about 5 minutes on 2 cores
    python bench/async.py --quick    # fewer events, rounds and steps
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from fedrsu.common import tracking_schema as S
from fedrsu.config import config_from_dict
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig
from fedrsu.fl.asynchronous import AsyncClock

SEVENTEEN = ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "dair_v2x/yizhuang08", "dair_v2x/yizhuang09",
             "dair_v2x/yizhuang10", "dair_v2x/yizhuang13", "dair_v2x/yizhuang16", "lumpi/client0", "lumpi/client1",
             "lumpi/client2", "lumpi/client3", "lumpi/client4", "ips300/PC1", "ips300/PC2", "campus/rsu1",
             "campus/rsu2", "campus/rsu3"]
RURAL = SEVENTEEN[1::3]  # every third RSU on a cellular uplink
MIX = {"profiles": {"urban": {"step_s": 1.0, "down_mbps": 200.0, "up_mbps": 100.0, "jitter": 0.1},
                    "rural": {"step_s": 2.0, "down_mbps": 20.0, "up_mbps": 5.0, "jitter": 0.3}},
       "assign": {c: "rural" for c in RURAL}, "default_profile": "urban"}


def clock_events_per_s(n_clients: int, concurrency: int, events: int) -> tuple[float, float]:
    ids = [f"pop/{i:05d}" for i in range(n_clients)]
    strag = StragglerConfig(profiles={"urban": LatencyProfile(step_s=1.0, jitter=0.1, availability=0.98),
                                      "rural": LatencyProfile(step_s=2.0, up_mbps=5.0, jitter=0.3, availability=0.8)},
                            assign={c: "rural" for c in ids[::3]}, default_profile="urban")
    clock = AsyncClock(strag, ids, concurrency, 0, lambda c: 10, 2_700_000)
    t0 = time.perf_counter()
    done = 0
    while done < events:
        done += len(clock.fill(0))
        clock.pop()
        done += 1
    return done / (time.perf_counter() - t0), clock.clock_s


def smoke_config(mode: str, rounds: int, steps: int, **fl) -> dict:
    return {"data": {"clients": SEVENTEEN, "unseen_clients": [], "num_points": 256, "synthetic_size": "smoke"},
            "model": {"backbone": "flownet3d", "preset": "tiny"},
            "train": {"max_local_steps": steps, "batch_size": 2}, "eval": {"max_pairs": 2},
            "fl": {"algorithm": "fedavg", "rounds": rounds, "mode": mode, "stragglers": MIX, **fl},
            "runtime": {"torch_threads": 1}}


class Busy:
    """Sums the training time of every fit an executor returns (its ``fit`` and ``fit_result``)."""

    def __init__(self, executor):
        self.total = 0.0
        fit, fit_result = executor.fit, executor.fit_result

        def timed_fit(*a, **k):
            out = fit(*a, **k)
            self.total += sum(getattr(u, "train_time_s", 0.0) for u in out.values())
            return out

        def timed_result(key):
            out = fit_result(key)
            self.total += getattr(out, "train_time_s", 0.0)
            return out

        executor.fit, executor.fit_result = timed_fit, timed_result


def ray_busy_share(mode: str, rounds: int, steps: int) -> float:
    """The actors' share of time spent training, after a warm-up round: synchronous ``rounds`` rounds of 17 fits,
    or as many asynchronous fits (server steps of 3), the fits still in flight at the end taken too."""
    from actors.launch import local_server

    fl = {"async": {"buffer_size": 3, "concurrency": 17}} if mode == "async" else {}
    n = rounds if mode == "sync" else 1 + (rounds - 1) * 17 // 3
    cfg = config_from_dict(smoke_config(mode, n, steps, eval_every=100000, **fl))
    cfg = cfg.with_overrides({"runtime.clients_per_actor": "auto"})
    with local_server(cfg) as exp:
        busy = Busy(exp.executor)
        exp.step()  # warm-up: the first fits load the data and the model
        busy.total = 0.0
        t0 = time.perf_counter()
        while not exp.done:
            exp.step()
        if exp.async_server is not None:
            exp.async_server.state_dict()  # takes the result of every fit still in flight
        wall = time.perf_counter() - t0
        slots = len(exp.executor.hosts)
    return busy.total / (slots * wall)


def time_to_accuracy(rounds: int, steps: int) -> dict[str, float]:
    from fedrsu.runs.in_process import in_process_experiment

    sync = in_process_experiment(config_from_dict(smoke_config("sync", rounds, steps)))
    hist = sync.run()
    sync.close()
    best = min(hist, key=lambda h: h[S.SEEN_EPE3D])  # the accuracy synchronous FedAvg reaches, and when it first does
    target, sync_s = best[S.SEEN_EPE3D], best[S.TIME_SIM_CLOCK_S]
    fedbuff = in_process_experiment(config_from_dict(smoke_config(
        "async", rounds * 17 // 3 * 2, steps, **{"async": {"buffer_size": 3, "concurrency": 17}})))
    reached = None
    for m in fedbuff.rounds():
        if m.get(S.SEEN_EPE3D, np.inf) <= target:
            reached = m[S.TIME_SIM_CLOCK_S]
            break
    last = fedbuff.history[-1]
    fedbuff.close()
    return {"sync_epe3d": target, "sync_sim_s": sync_s, "async_sim_s": reached if reached is not None else np.nan,
            "async_best_epe3d": min(h.get(S.SEEN_EPE3D, np.inf) for h in fedbuff.history), "async_last_sim_s": last[S.TIME_SIM_CLOCK_S]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("FEDRSU_CACHE", tempfile.mkdtemp(prefix="fedrsu_async_"))
    events = 50_000 if args.quick else 300_000
    rate, sim_s = clock_events_per_s(10_000, 1_000, events)
    print(f"event clock, 10,000 clients, 1,000 in flight: {rate:,.0f} simulated events/s ({sim_s:,.0f} simulated s)")

    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             object_store_memory=512 * 1024**2)
    try:
        rounds, steps = (3, 2) if args.quick else (5, 4)
        busy = {m: ray_busy_share(m, rounds, steps) for m in ("sync", "async")}
    finally:
        ray.shutdown()
    print(f"on Ray, 17 clients, actors busy training: sync {busy['sync']:.2f}, async {busy['async']:.2f} of their time")

    tta = time_to_accuracy(*((2, 2) if args.quick else (4, 4)))
    ratio = tta["async_sim_s"] / tta["sync_sim_s"]
    print(f"time to accuracy (smoke, urban/rural): sync FedAvg's best seen epe3d {tta['sync_epe3d']:.4f} at "
          f"{tta['sync_sim_s']:.1f} simulated s; FedBuff K=3 at {tta['async_sim_s']:.1f} s (ratio {ratio:.2f}; "
          f"its best {tta['async_best_epe3d']:.4f} by {tta['async_last_sim_s']:.1f} s)")
    print(json.dumps({"bench": "async", "clock_events_per_s": round(rate), "busy_async": round(busy["async"], 3),
                      "busy_sync": round(busy["sync"], 3), "time_to_accuracy_ratio": round(float(ratio), 3),
                      "quick": args.quick}))


if __name__ == "__main__":
    main()
