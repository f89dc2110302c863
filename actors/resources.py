"""What a trial reserves: one bundle for the server actor and one per client actor.

Resources follow the cluster and the config: ``runtime.client_cpus: null`` shares the
largest node's CPUs among the trial's actors (so a 2-core laptop and a 64-core cluster
both run without edits); an explicit value that no node can hold is an error raised
before anything starts, never a silent pending actor.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from fedrsu.config import ConfigError, ExperimentConfig

MIN_CLIENT_CPUS = 0.05


class ResourceError(ValueError):
    """The requested resources can never be satisfied by this cluster."""


@dataclass(frozen=True)
class TrialResources:
    server_cpus: float
    client_cpus: float
    num_clients: int
    torch_threads: int
    strategy: str = "PACK"  # placement-group strategy (runtime.placement)

    @property
    def bundles(self) -> list[dict[str, float]]:
        # bundle 0 is the (idle) Tune trainable itself: empty, so it is dropped by Tune
        return [{}] + [{"CPU": self.server_cpus}] + [{"CPU": self.client_cpus}] * self.num_clients

    @property
    def total_cpus(self) -> float:
        return self.server_cpus + self.client_cpus * self.num_clients


def client_slots(server: float, client: float, node_cpus: list[float]) -> int:
    """How many client bundles of ``client`` CPUs the nodes hold next to one server bundle
    (placed on whichever node leaves the most slots): exact for equal client bundles."""
    eps = 1e-9
    best = -1
    for i, cap in enumerate(node_cpus):
        if cap + eps < server:
            continue
        rest = [c - server if j == i else c for j, c in enumerate(node_cpus)]
        best = max(best, sum(math.floor(max(r, 0.0) / client + eps) for r in rest))
    return best


def derive_resources(cfg: ExperimentConfig, num_clients: int, node_cpus: list[float]) -> TrialResources:
    """Bundle sizes of one trial on a cluster whose nodes have ``node_cpus`` CPUs.

    Raises before anything starts when the bundles can never be placed: a client larger than
    every node, more CPUs than the cluster has, or bundles that do not pack into the nodes.
    """
    if not node_cpus or max(node_cpus) <= 0:
        raise ResourceError("the Ray cluster reports no CPUs")
    largest, total = max(node_cpus), sum(node_cpus)
    server = cfg.runtime.server_cpus
    if cfg.runtime.client_cpus is None:
        client = next((c / 100 for c in range(100, round(MIN_CLIENT_CPUS * 100) - 1, -1)
                       if client_slots(server, c / 100, node_cpus) >= num_clients), MIN_CLIENT_CPUS)
    else:
        client = cfg.runtime.client_cpus
        if client > largest:
            raise ConfigError("runtime.client_cpus", f"{client} CPUs per client, but the largest node has {largest:g}")
    needed = server + client * num_clients
    if needed > total + 1e-9:
        raise ResourceError(
            f"a trial needs {needed:g} CPUs ({num_clients} client actors x {client:g} + server {server:g}) "
            f"but the cluster has {total:g}; lower runtime.client_cpus or the number of clients"
        )
    slots = client_slots(server, client, node_cpus)
    if slots < num_clients:
        raise ResourceError(
            f"{num_clients} client bundles of {client:g} CPU and a server bundle of {server:g} CPU do not fit into "
            f"nodes with {node_cpus} CPUs (room for {max(slots, 0)} clients); lower runtime.client_cpus"
        )
    threads = cfg.runtime.torch_threads or max(1, int(client))
    return TrialResources(server_cpus=server, client_cpus=client, num_clients=num_clients, torch_threads=threads,
                          strategy=cfg.runtime.placement.upper())
