"""The FedAvg workload both harnesses of ``bench/vs_flower.py`` run, from fedrsu's model and data code.

The 17 RSU clients of synthetic RSU-SF (smoke size: 6 training pairs each), FlowNet3D
``tiny``, 512 points per cloud, batch 2 (3 local steps per round), Adam 4e-4, 5 rounds, every
client every round, one torch thread per client. Importable without Ray (the Flower venv).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

ROUNDS = 5


def workload_config(clients_per_actor: int | str = 1):
    """The workload's config; ``clients_per_actor``: fedrsu's ``runtime.clients_per_actor`` (1: an actor
    per client, ``auto``: an actor per core hosting its share of the clients)."""
    from fedrsu.config import config_from_dict
    from fedrsu.catalog import RSU_CLIENTS

    return config_from_dict({
        "data": {"clients": list(RSU_CLIENTS), "unseen_clients": [], "num_points": 512},
        "model": {"backbone": "flownet3d", "preset": "tiny"}, "train": {"batch_size": 2},
        "fl": {"algorithm": "fedavg", "rounds": ROUNDS, "eval_every": 1000},
        "runtime": {"torch_threads": 1, "clients_per_actor": clients_per_actor},
    })


def save_result(path: str | Path, params: dict[str, np.ndarray], report: dict) -> None:
    """Final global weights (``.npz``) and the timing report (``.json`` next to it)."""
    path = Path(path)
    np.savez(path.with_suffix(".npz"), **params)
    path.with_suffix(".json").write_text(json.dumps(report, indent=1))


def now() -> float:
    return time.time()
