"""Ray runtime costs, measured side by side in one run on this machine.

1. Orchestration efficiency: one FedAvg round with 17 client actors (the RSUs, FlowNet3D tiny) against
   the ideal: the clients' own training time (each measured in this process, 1 torch thread)
   spread over the cores, plus the aggregation measured in process; each Ray round right after
   its ideal, the ratio is the median over pairs. By default as many clients train at once as
   they have CPUs (``runtime.max_concurrent_fits``); also all 17 at once, on the same actors.
   Also the CPU the idle runtime burns between rounds (the client actors and Ray's own
   processes): on 2 cores, a share of the machine every round pays on top of training.
2. Start-up of 21 client actors (the 17 RSUs and 4 vehicles, FlowStep3D ``paper`` preset,
   1024 points), fresh and reused.
3. Memory of those 21 actors: resident (RSS), proportional (PSS: shared library pages split
   between processes) and private (USS) per actor and in total, idle after start-up, peak
   during one training round, and idle after it.

    python bench/runtime.py            # about 5-10 minutes on 2 cores
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.proctree import descendants  # noqa: E402  (bench/ is on the path as the script's folder)

CORES = os.cpu_count() or 1
MiB = 1024**2


def proc_memory(pid: int) -> dict[str, float]:
    """RSS, PSS, USS and peak RSS of one process in MiB (from /proc)."""
    out = {}
    with open(f"/proc/{pid}/smaps_rollup") as fh:
        fields = {line.split(":")[0]: int(line.split()[1]) for line in fh if line.split()[1:2] and line.split()[1].isdigit()}
    out["rss"], out["pss"] = fields["Rss"] / 1024, fields["Pss"] / 1024
    out["uss"] = (fields["Private_Clean"] + fields["Private_Dirty"]) / 1024
    with open(f"/proc/{pid}/status") as fh:
        out["peak_rss"] = next(int(line.split()[1]) for line in fh if line.startswith("VmHWM")) / 1024
    return out


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def idle_cpu(actor_pids: list[int], seconds: float = 10.0) -> dict[str, float]:
    """CPU the idle runtime burns, in % of one core: the client actors between rounds, and Ray's
    own processes (raylet, GCS, agents). On 2 cores this is what a round pays on top of training."""
    system = [p for p in descendants(os.getpid()) if p not in set(actor_pids)]
    before = {p: _cpu_ticks(p) for p in actor_pids + system}
    time.sleep(seconds)
    used = {}
    for p, t in before.items():
        try:
            used[p] = _cpu_ticks(p) - t
        except OSError:
            continue
    pct = lambda ps: 100.0 * sum(used.get(p, 0) for p in ps) / os.sysconf("SC_CLK_TCK") / seconds  # noqa: E731
    return {"actors_pct_core": pct(actor_pids), "system_pct_core": pct(system), "actors": len(actor_pids)}


def memory_table(pids: list[int]) -> dict[str, float]:
    per = [proc_memory(p) for p in pids]
    return {f"{k}_{agg}": fn([m[k] for m in per]) for k in ("rss", "pss", "uss", "peak_rss")
            for agg, fn in (("total", sum), ("mean", statistics.mean), ("max", max))}


def efficiency_config(**runtime):
    from fedrsu.config import config_from_dict
    from fedrsu.catalog import RSU_CLIENTS

    return config_from_dict({  # the 17 RSUs of RSU-SF, all training
        "data": {"clients": list(RSU_CLIENTS), "unseen_clients": [], "num_points": 512},
        "model": {"backbone": "flownet3d", "preset": "tiny"}, "train": {"batch_size": 2},
        "fl": {"algorithm": "fedavg", "rounds": 10, "eval_every": 1000}, "runtime": {"torch_threads": 1, **runtime},
    })


class IdealRound:
    """Every client's own training time in this process, spread over the cores, plus aggregation."""

    def __init__(self, cfg):
        import torch

        from fedrsu.fl.algorithms import build_algorithm
        from fedrsu.sceneflow.model import build_model, initial_params
        from fedrsu.rsu.client import RSUClient
        from fedrsu.common.tuning.memory import reuse_freed_memory
        from fedrsu.common.params import trainable_keys
        from fedrsu.fl.plan import plan_clients
        from fedrsu.fl.server_opt import ServerOptimizer

        torch.set_num_threads(1)
        reuse_freed_memory()  # the client actors' heap policy (fedrsu.common.tuning.memory)
        self.algo = build_algorithm("fedavg")
        self.params = initial_params(cfg)
        self.clients = [RSUClient(s, cfg, self.algo) for s in plan_clients(cfg, self.algo).specs]
        for c in self.clients:
            c.fit(0, self.params, {})  # warm: first-call costs are not training time
        self.opt = ServerOptimizer(self.algo.server_opt, self.params, set(trainable_keys(build_model(cfg))))

    def measure(self, round_idx: int) -> dict[str, float]:
        times, cpu, updates = [], [], []
        for c in self.clients:
            t0, c0 = time.perf_counter(), time.process_time()
            updates.append(c.fit(round_idx, self.params, {}))
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        t0 = time.perf_counter()
        self.opt.step(self.params, self.algo.aggregate(updates, self.params, frozenset(self.opt.keys)))
        agg = time.perf_counter() - t0
        return {"client_train_s_sum": sum(times), "client_train_s_max": max(times), "client_cpu_s_sum": sum(cpu),
                "aggregate_s": agg, "ideal_round_s": max(sum(times) / CORES, max(times)) + agg,
                "cpu_ideal_round_s": sum(cpu) / CORES + agg, "clients": len(self.clients)}


def paired_rounds(exp, ideal: IdealRound, pairs: int) -> list[tuple[dict, float]]:
    """(ideal, Ray round-loop time) pairs measured back to back, after a warm Ray round. The
    round-loop time covers sampling, training and aggregation (no evaluation)."""
    exp.step()
    out = []
    for _ in range(pairs):
        ref = ideal.measure(exp.state.round)
        exp.step()
        out.append((ref, exp.last_record.duration_s))
    return out


def efficiency(pairs: int = 5) -> dict[str, float]:
    from tools.actor_reuse import reusable_local_server, reusing_local_server

    cfg = efficiency_config()  # default: as many clients train at once as they have CPUs (2 here)
    ideal = IdealRound(cfg)
    with reusable_local_server(cfg) as exp:
        windowed = paired_rounds(exp, ideal, pairs)
        idle = idle_cpu([i["pid"] for i in exp.executor.info.values()])
        actors = list(exp.executor.hosts)
        with reusing_local_server(efficiency_config(max_concurrent_fits=len(cfg.data.clients)), actors) as exp2:
            at_once = paired_rounds(exp2, ideal, pairs)
    ratio = lambda ps, key="ideal_round_s": statistics.median(r / i[key] for i, r in ps)  # noqa: E731
    last = windowed[-1][0]
    return {**last, "idle": idle, "ratio": ratio(at_once), "ratio_window": ratio(windowed),
            "ratio_window_cpu": ratio(windowed, "cpu_ideal_round_s"),
            "ideal_round_s": statistics.median(i["ideal_round_s"] for i, _ in at_once),
            "ray_round_s": statistics.median(r for _, r in at_once), "ray_round_window_s": statistics.median(r for _, r in windowed),
            "pairs": [(round(i["ideal_round_s"], 2), round(r, 2)) for i, r in at_once],
            "pairs_window": [(round(i["ideal_round_s"], 2), round(r, 2)) for i, r in windowed]}


def memory_config(**runtime):
    from fedrsu.config import config_from_dict
    from fedrsu.catalog import RSU_CLIENTS

    return config_from_dict({  # all 21 clients of RSU-SF train: 17 RSUs and the 4 vehicles
        "data": {"clients": list(RSU_CLIENTS), "unseen_clients": [], "vehicle_clients": 4, "num_points": 1024},
        "model": {"backbone": "flowstep3d", "preset": "paper"}, "train": {"batch_size": 2, "max_local_steps": 1},
        "fl": {"algorithm": "fedavg", "rounds": 1, "eval_every": 1000}, "runtime": {"torch_threads": 1, **runtime},
    })


def startup_and_memory() -> dict[str, float]:
    from fedrsu.fl.round import run_round
    from tools.actor_reuse import reusable_local_server, reusing_local_server

    cfg = memory_config()
    t0 = time.perf_counter()
    with reusable_local_server(cfg) as exp:
        startup = time.perf_counter() - t0
        pids = [i["pid"] for i in exp.executor.info.values()]
        idle = memory_table(pids)
        actors = list(exp.executor.hosts)
        t0 = time.perf_counter()
        with reusing_local_server(cfg, actors) as again:
            reuse = time.perf_counter() - t0
            # one training round of the 21 clients (no evaluation)
            run_round(again.state, again.algorithm, again.executor, again.plan.population, seed=0, participation=1.0)
            after = memory_table(pids)
    return {"actors": len(pids), "startup_s": startup, "reuse_s": reuse, "idle": idle, "after_round": after}


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    from fedrsu.catalog import ALL_CLIENT_IDS
    from fedrsu.data.training.sources import ensure_synthetic_dataset

    ensure_synthetic_dataset(efficiency_config().data, list(ALL_CLIENT_IDS))
    # Ray runs its workers at niceness 15; the ideal runs here at 0. On a shared machine that alone
    # starves the actors, so they run at the driver's priority for a like-for-like comparison.
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(address="local", num_cpus=CORES, include_dashboard=False, object_store_memory=200 * MiB, log_to_driver=False)
    try:
        eff = efficiency()
        mem = startup_and_memory()
    finally:
        ray.shutdown()
    ratio, ratio_w = eff["ratio"], eff["ratio_window"]
    print(f"\n1. one FedAvg round, {eff['clients']} clients (FlowNet3D tiny, 512 points), {CORES} cores")
    print(f"   {'clients training time, sum / max':<44} {eff['client_train_s_sum']:7.2f} s / {eff['client_train_s_max']:.2f} s")
    print(f"   {'aggregation in process':<44} {eff['aggregate_s']:7.3f} s")
    print(f"   {'clients CPU time, sum':<44} {eff['client_cpu_s_sum']:7.2f} s")
    print(f"   {'ideal round (sum / cores + aggregation)':<44} {eff['ideal_round_s']:7.2f} s  (from CPU time: {eff['cpu_ideal_round_s']:.2f} s)")
    print(f"   {f'Ray round, {CORES} clients at once (default)':<44} {eff['ray_round_window_s']:7.2f} s  = {ratio_w:.3f} x ideal "
          f"({eff['ratio_window_cpu']:.3f} x CPU ideal)  (ideal, Ray) {eff['pairs_window']}")
    print(f"   {'Ray round, all clients at once':<44} {eff['ray_round_s']:7.2f} s  = {ratio:.3f} x ideal  (ideal, Ray) {eff['pairs']}")
    idle = eff["idle"]
    idle_share = (idle["actors_pct_core"] + idle["system_pct_core"]) / CORES
    print(f"   {'idle runtime between rounds':<44} {idle['actors']} client actors {idle['actors_pct_core']:.1f} % of a core, "
          f"Ray's processes {idle['system_pct_core']:.1f} %: {idle_share:.1f} % of the {CORES} cores")
    print(f"\n2. start-up of {mem['actors']} client actors (FlowStep3D paper): fresh {mem['startup_s']:.1f} s, "
          f"reusing running actors {mem['reuse_s']:.1f} s")
    print(f"\n3. memory of the {mem['actors']} actors (MiB)        total      mean       max")
    for label, table in (("idle after start-up", mem["idle"]), ("after one training round", mem["after_round"])):
        for k in ("rss", "pss", "uss", "peak_rss"):
            print(f"   {label:<26} {k.upper():<8} {table[f'{k}_total']:9.0f} {table[f'{k}_mean']:9.0f} {table[f'{k}_max']:9.0f}")
    print(json.dumps({
        "bench": "runtime", "cores": CORES, "round_vs_ideal": round(ratio_w, 3), "round_vs_cpu_ideal": round(eff["ratio_window_cpu"], 3),
        "round_vs_ideal_all_at_once": round(ratio, 3),
        "idle_runtime_pct_of_cores": round(idle_share, 1), "idle_actor_pct_core_each": round(idle["actors_pct_core"] / idle["actors"], 2),
        "ideal_round_s": round(eff["ideal_round_s"], 3), "ray_round_s": round(eff["ray_round_s"], 3),
        "ray_round_window_s": round(eff["ray_round_window_s"], 3), "startup_21_actors_s": round(mem["startup_s"], 1),
        "reuse_21_actors_s": round(mem["reuse_s"], 1),
        "rss_total_gib": round(mem["after_round"]["rss_total"] / 1024, 2), "pss_total_gib": round(mem["after_round"]["pss_total"] / 1024, 2),
        "pss_idle_total_gib": round(mem["idle"]["pss_total"] / 1024, 2),
        "peak_rss_total_gib": round(mem["after_round"]["peak_rss_total"] / 1024, 2),
        "rss_per_actor_mib": round(mem["after_round"]["rss_mean"]), "pss_per_actor_mib": round(mem["after_round"]["pss_mean"]),
    }))


if __name__ == "__main__":
    main()
