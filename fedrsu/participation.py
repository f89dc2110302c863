"""Client sampling that depends only on (seed, round): every algorithm and backbone of a
grid sees the same clients in the same round (paper Sec. V: partial participation samples
a fraction of the clients per round, uniformly without replacement, floored as in the
reference ``random.sample(range(N), int(N * fraction))``)."""
from __future__ import annotations

import math

import numpy as np


def clients_per_round(population: int, fraction: float) -> int:
    return max(1, min(population, math.floor(population * fraction + 1e-9)))


def sample_clients(seed: int, round_idx: int, population: list[str] | tuple[str, ...], fraction: float) -> list[str]:
    """The clients of round ``round_idx``, in population order."""
    k = clients_per_round(len(population), fraction)
    if k == len(population):
        return list(population)
    rng = np.random.default_rng([seed, round_idx, 0xFED])
    chosen = set(rng.choice(len(population), size=k, replace=False).tolist())
    return [c for i, c in enumerate(population) if i in chosen]
