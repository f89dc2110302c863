"""Which client actor hosts which clients (``runtime.clients_per_actor``). Pure: no Ray here.

By default every client is its own actor (the paper's system model: one process per RSU, its data
where it lives). ``clients_per_actor: N`` packs the clients into ``ceil(clients / N)`` actors and
``auto`` starts as many actors as the trial has slots to train in (whole CPUs next to the server,
or whole GPUs when the clients get GPUs), at most one per client. A hosting actor keeps each hosted
client's shard, model and personal state across rounds, exactly as a one-client actor does.

When the hosts build their clients at start (:func:`preloads`), clients go to hosts round-robin in plan
order (client ``i`` to host ``i % hosts``), so the training clients spread evenly over them; otherwise a client
gets its host when it is first used (``actors.ray_executor.RayExecutor._assign``), every host holding every spec.
"""
from __future__ import annotations

import math
from typing import Sequence, TypeVar

from fedrsu.config import ExperimentConfig

T = TypeVar("T")

# Runs with at most this many clients load every client's data and model when its actor starts (a bad
# shard fails the start, before round 0) unless an actor hosts more than ``runtime.live_clients_per_actor``;
# larger runs (populations) build a client when it is first used (see actors.client_actor).
PRELOAD_MAX_CLIENTS = 64


def training_slots(cfg: ExperimentConfig, node_cpus: Sequence[float], node_gpus: Sequence[float] | None) -> int:
    """Slots a trial trains in: the cluster's whole GPUs when its clients get GPUs (``runtime.device``
    not ``cpu`` and ``runtime.client_gpus`` not 0), else its CPUs next to the server rounded to whole
    ones (2 on a 2-core machine with the default 0.05-CPU server: the client actors get 0.97 each); at least 1."""
    gpus = sum(math.floor(g + 1e-9) for g in (node_gpus or ()))
    wants_gpu = cfg.runtime.device != "cpu" and (cfg.runtime.client_gpus is None or cfg.runtime.client_gpus > 0)
    if gpus > 0 and wants_gpu:
        return max(1, gpus)
    return max(1, math.floor(sum(node_cpus) - cfg.runtime.server_cpus + 0.5))  # the server's sliver does not cost a slot


def host_count(cfg: ExperimentConfig, num_clients: int, node_cpus: Sequence[float],
               node_gpus: Sequence[float] | None = None) -> int:
    """How many client actors a trial with ``num_clients`` clients starts (see the module doc)."""
    per = cfg.runtime.clients_per_actor
    if num_clients <= 0:
        return 0
    if per == "auto":
        return min(num_clients, training_slots(cfg, node_cpus, node_gpus))
    return math.ceil(num_clients / int(per))


def preloads(cfg: ExperimentConfig, num_clients: int, hosts: int) -> bool:
    """Whether the client actors build all their clients when they start (see :data:`PRELOAD_MAX_CLIENTS`)."""
    return num_clients <= PRELOAD_MAX_CLIENTS and math.ceil(num_clients / max(1, hosts)) <= cfg.runtime.live_clients_per_actor


def assign_hosts(clients: Sequence[T], hosts: int) -> list[tuple[T, ...]]:
    """``clients`` split over ``hosts`` actors round-robin, in order (each host's clients in plan order)."""
    if hosts <= 0:
        return []
    return [tuple(clients[h::hosts]) for h in range(hosts)]
