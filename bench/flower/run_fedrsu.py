"""fedrsu side of ``bench/vs_flower.py`` and ``bench/vs_pfl.py``: the workload on the Ray runtime, 17 client
actors, or with ``auto`` as the second argument one actor per core hosting its share of the 17 clients, or with
``inprocess`` every client in this process (``fedrsu.runs.in_process``, no Ray).

Ray starts as ``actors.launch.local_server`` starts a local one (``actors.local_ray.init_local_ray``: loopback,
token authentication, lean)."""
from __future__ import annotations

import sys
import time

T_PROCESS = time.time()
import os  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from workload import now, save_result, workload_config  # noqa: E402


def run_rounds(exp) -> tuple[list[float], list[float]]:
    """(seconds of each round, its mean training loss) of the workload's rounds of ``exp``."""
    rounds, losses = [], []
    for _ in range(workload_config().fl.rounds):
        t = now()
        metrics = exp.step()
        rounds.append(now() - t)
        losses.append(metrics["train/loss"])
    return rounds, losses


def main_in_process(out: str) -> None:
    import torch

    from fedrsu.common.tuning.memory import reuse_freed_memory
    from fedrsu.runs.in_process import in_process_experiment

    t_imports = t0 = now()
    torch.set_num_threads(1)
    reuse_freed_memory()  # the client actors' heap policy: the same training speed as theirs
    exp = in_process_experiment(workload_config())  # the initial model and the clients built: ready for round 1
    t_ready = now()
    rounds, losses = run_rounds(exp)
    params = exp.state.params
    t_end_rounds = now()
    exp.close()
    t1 = now()
    save_result(out, params, {"harness": "fedrsu in process", "process_start": T_PROCESS, "imports_s": t_imports - T_PROCESS,
                              "run_s": t1 - t0, "startup_s": t_ready - t0, "t_ready": t_ready, "rounds_s": rounds,
                              "teardown_s": t1 - t_end_rounds, "train_loss": losses})


def main(out: str, clients_per_actor: int | str = 1) -> None:
    import ray

    from actors.launch import local_server
    from actors.local_ray import init_local_ray

    t_imports = now()
    cfg = workload_config(clients_per_actor)
    t0 = now()
    init_local_ray(lean=True, num_cpus=os.cpu_count(), include_dashboard=False, object_store_memory=200 * 1024**2,
                   log_to_driver=False)  # as actors.launch.local_server starts one
    t_ray = now()
    with local_server(cfg) as exp:
        t_ready = now()
        rounds, losses = run_rounds(exp)
        params = exp.state.params
    t_end_rounds = now()
    ray.shutdown()
    t1 = now()
    save_result(out, params, {"harness": f"fedrsu clients_per_actor={clients_per_actor}", "process_start": T_PROCESS, "imports_s": t_imports - T_PROCESS,
                              "run_s": t1 - t0, "ray_init_s": t_ray - t0, "startup_s": t_ready - t0, "t_ready": t_ready,
                              "rounds_s": rounds, "teardown_s": t1 - t_end_rounds, "train_loss": losses})


if __name__ == "__main__":
    per = sys.argv[2] if len(sys.argv) > 2 else "1"
    if per == "inprocess":
        main_in_process(sys.argv[1])
    else:
        main(sys.argv[1], per if per == "auto" else int(per))
