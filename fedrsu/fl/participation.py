"""Client sampling that depends only on (seed, round): every algorithm and backbone of a
grid sees the same clients in the same round (paper Sec. V: partial participation samples
a fraction of the clients per round, uniformly without replacement, floored as in the
reference ``random.sample(range(N), int(N * fraction))``).

Over-selection (FedScale's ``overcommitment``, Lai et al., OSDI 2021) samples
``ceil(K * factor)`` clients so that the first K to report can be kept
(:mod:`fedrsu.fl.stragglers`).
"""
from __future__ import annotations

import math

import numpy as np


def clients_per_round(population: int, fraction: float) -> int:
    return max(1, min(population, math.floor(population * fraction + 1e-9)))


def sample_clients(seed: int, round_idx: int, population: list[str] | tuple[str, ...], fraction: float,
                   overselect: float = 1.0) -> list[str]:
    """The clients asked to train in round ``round_idx``, in population order.

    ``overselect`` >= 1 asks ``ceil(K * overselect)`` clients (at most the population),
    K = :func:`clients_per_round`.
    """
    if overselect < 1:
        raise ValueError(f"overselect must be >= 1, got {overselect}")
    k = clients_per_round(len(population), fraction)
    k = min(len(population), math.ceil(k * overselect - 1e-9))
    if k == len(population):
        return list(population)
    rng = np.random.default_rng([seed, round_idx, 0xFED])
    chosen = set(rng.choice(len(population), size=k, replace=False).tolist())
    return [c for i, c in enumerate(population) if i in chosen]
