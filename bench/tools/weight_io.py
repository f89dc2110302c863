"""Per-call weight handling of a hosted client's ``fit``: load the received weights into the actor's model and
export the update, as ``fedrsu.fl.client.FLClient.fit`` does (``fedrsu.common.params.set_params`` then
``get_params``), on the workload's model (``bench/flower/workload.py``).

The received weights are read-only arrays, as Ray hands them to an actor (views of the object store). Timed
alternately with the path before issue 33 (:func:`state_dict_set` / :func:`state_dict_get`: a fresh
``state_dict()`` per call, a numpy copy of every array before copying it into its tensor), so both see the
same machine load.

    python bench/tools/weight_io.py     # one JSON line
"""
from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flower"))


def state_dict_set(module, params) -> None:
    """How ``set_params`` loaded weights before issue 33 (the reference this bench compares with)."""
    import numpy as np
    import torch

    state = module.state_dict()
    with torch.no_grad():
        for k, v in params.items():
            state[k].copy_(torch.from_numpy(np.array(v, copy=True)).to(state[k].dtype))


def state_dict_get(module):
    """How ``get_params`` exported weights before issue 33."""
    state = module.state_dict()
    return {k: t.detach().cpu().numpy().copy() for k, t in state.items()}


def weight_io_bench(calls: int = 300) -> dict[str, float]:
    """Median microseconds of one load + export, now and before issue 33, over ``calls`` alternated calls;
    both must give the same weights."""
    import numpy as np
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

    contenders = {"now": (P.set_params, P.get_params), "before": (state_dict_set, state_dict_get)}
    times: dict[str, dict[str, list[float]]] = {n: {"load": [], "export": []} for n in contenders}
    out = {}
    for i in range(calls + 1):
        for name, (load, export) in contenders.items():
            t0 = time.perf_counter()
            load(model, received)
            t1 = time.perf_counter()
            out[name] = export(model)
            t2 = time.perf_counter()
            if i:  # the first call of each builds what it caches
                times[name]["load"].append(t1 - t0)
                times[name]["export"].append(t2 - t1)
    if any(not np.array_equal(out["now"][k], out["before"][k]) for k in out["before"]) or out["now"].keys() != out["before"].keys():
        raise AssertionError("the two weight paths disagree")
    med = {n: {k: statistics.median(v) * 1e6 for k, v in t.items()} for n, t in times.items()}
    res = {"weight_io_tensors": len(received), "weight_io_bytes": P.nbytes(received), "weight_io_calls": calls}
    for n, m in med.items():
        suffix = "" if n == "now" else "_before"
        res.update({f"weight_io_us{suffix}": round(m["load"] + m["export"], 1),
                    f"weight_load_us{suffix}": round(m["load"], 1), f"weight_export_us{suffix}": round(m["export"], 1)})
    return res


if __name__ == "__main__":
    print(json.dumps(weight_io_bench()))
