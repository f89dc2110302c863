"""A fixed-seed fingerprint of every algorithm's in-process run, to compare a refactoring before and after.

Each registered algorithm runs 2 rounds of a tiny FlowNet3D on 2 synthetic RSU clients (and one unseen
client), partial participation and stragglers off, in this process. The fingerprint holds every final
metric (timings left out) and the float64 sum of every global weight tensor, both as exact ``repr``s,
so two runs of the same code give identical JSON and any numeric change shows.

    python bench/tools/fingerprint.py > before.json   # on the old tree
    python bench/tools/fingerprint.py > after.json    # on the new tree
    diff before.json after.json                       # empty: behaviour unchanged
"""
from __future__ import annotations

import json
import os
import sys
import tempfile

import numpy as np
import torch

from fedrsu.fl.algorithms import algorithm_names
from fedrsu.config import config_from_dict
from fedrsu.runs.in_process import in_process_experiment

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]
UNSEEN = ["campus/rsu1"]


def fingerprint(name: str) -> dict:
    cfg = config_from_dict({
        "data": {"clients": CLIENTS, "unseen_clients": UNSEEN, "num_points": 128, "synthetic_size": "smoke"},
        "model": {"backbone": "flownet3d", "preset": "tiny"},
        "train": {"max_local_steps": 2, "batch_size": 2},
        "fl": {"algorithm": name, "rounds": 2},
        "runtime": {"torch_threads": 1},
    })
    exp = in_process_experiment(cfg)
    history = exp.run()
    final = {k: repr(v) for k, v in history[-1].items()
             if isinstance(v, (int, float)) and not k.startswith("time/")}
    sums = {k: repr(float(np.asarray(v, dtype=np.float64).sum())) for k, v in sorted(exp.state.params.items())}
    exp.close()
    return {"metrics": final, "weight_sums": sums}


def main() -> None:
    os.environ.setdefault("FEDRSU_CACHE", tempfile.mkdtemp(prefix="fedrsu_fp_"))
    torch.set_num_threads(1)
    names = sys.argv[1:] or algorithm_names()
    json.dump({n: fingerprint(n) for n in names}, sys.stdout, indent=1, sort_keys=True)
    print()


if __name__ == "__main__":
    main()
