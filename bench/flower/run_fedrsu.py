"""fedrsu side of ``bench/vs_flower.py``: the workload on the Ray runtime, 17 client actors, or with
``auto`` as the second argument one actor per core hosting its share of the 17 clients."""
from __future__ import annotations

import sys
import time

T_PROCESS = time.time()
import os  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from workload import now, save_result, workload_config  # noqa: E402


def main(out: str, clients_per_actor: int | str = 1) -> None:
    import ray

    from actors.launch import local_server

    t_imports = now()
    cfg = workload_config(clients_per_actor)
    t0 = now()
    ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, object_store_memory=200 * 1024**2,
             log_to_driver=False)
    t_ray = now()
    rounds, losses = [], []
    with local_server(cfg) as exp:
        t_ready = now()
        for _ in range(cfg.fl.rounds):
            t = now()
            metrics = exp.step()
            rounds.append(now() - t)
            losses.append(metrics["train/loss"])
        params = exp.state.params
    t_end_rounds = now()
    ray.shutdown()
    t1 = now()
    save_result(out, params, {"harness": f"fedrsu clients_per_actor={clients_per_actor}", "process_start": T_PROCESS, "imports_s": t_imports - T_PROCESS,
                              "run_s": t1 - t0, "ray_init_s": t_ray - t0, "startup_s": t_ready - t0, "rounds_s": rounds,
                              "teardown_s": t1 - t_end_rounds, "train_loss": losses})


if __name__ == "__main__":
    per = sys.argv[2] if len(sys.argv) > 2 else "1"
    main(sys.argv[1], per if per == "auto" else int(per))
