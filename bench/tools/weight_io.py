"""Per-call weight handling of a hosted client's ``fit``: load the received weights into the actor's model and
export the update, as ``fedrsu.fl.client.FLClient.fit`` does (``fedrsu.common.params.set_params`` then
``get_params``), on the workload's model (``bench/flower/workload.py``).

The received weights are read-only arrays, as Ray hands them to an actor (views of the object store).

    python bench/tools/weight_io.py     # one JSON line
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flower"))


def weight_io_bench(calls: int = 300) -> dict[str, float]:
    """Median microseconds of one load + export (and of each alone) over ``calls`` calls."""
    import torch

    from fedrsu.common import params as P
    from fedrsu.sceneflow.model import build_model, initial_params
    from workload import workload_config

    torch.set_num_threads(1)
    cfg = workload_config()
    model = build_model(cfg)
    received = initial_params(cfg)
    for v in received.values():
        v.flags.writeable = False  # as Ray delivers them

    def timed(fn) -> float:
        fn()
        times = []
        for _ in range(calls):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e6

    load = timed(lambda: P.set_params(model, received))
    export = timed(lambda: P.get_params(model))
    both = timed(lambda: (P.set_params(model, received), P.get_params(model)))
    return {"weight_io_us": round(both, 1), "weight_load_us": round(load, 1), "weight_export_us": round(export, 1),
            "weight_io_tensors": len(received), "weight_io_bytes": P.nbytes(received), "weight_io_calls": calls}


if __name__ == "__main__":
    print(json.dumps(weight_io_bench()))
