"""Client sampling depends only on (seed, round)."""
import numpy as np
import pytest

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import TrainConfig
from fedrsu.fl.participation import clients_per_round, sample_clients
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask

POP = [f"c{i}" for i in range(7)]


def test_clients_per_round_floors_like_the_reference():
    assert clients_per_round(7, 0.5) == 3
    assert clients_per_round(7, 1.0) == 7
    assert clients_per_round(3, 0.1) == 1  # never zero
    assert clients_per_round(10, 0.3) == 3  # 10 * 0.3 = 2.9999999999999996 in floating point


def test_sampling_is_a_function_of_seed_and_round():
    a = [sample_clients(0, r, POP, 0.5) for r in range(20)]
    assert a == [sample_clients(0, r, POP, 0.5) for r in range(20)]
    assert all(len(s) == 3 and s == sorted(s, key=POP.index) for s in a)
    assert len({tuple(s) for s in a}) > 5  # rounds differ
    assert a != [sample_clients(1, r, POP, 0.5) for r in range(20)]  # seeds differ
    assert sample_clients(0, 3, POP, 1.0) == POP


def test_overselection_samples_ceil_k_times_factor():
    assert len(sample_clients(0, 0, POP, 0.5, overselect=1.3)) == 4  # ceil(3 * 1.3)
    assert len(sample_clients(0, 0, POP, 0.5, overselect=10.0)) == 7
    with pytest.raises(ValueError, match="overselect"):
        sample_clients(0, 0, POP, 0.5, overselect=0.5)


def test_every_algorithm_sees_the_same_clients_each_round():
    tasks = {c: QuadraticTask(np.ones(1), np.full(1, float(i)), 1, 1) for i, c in enumerate(POP)}
    train = TrainConfig(optimizer="sgd", lr=0.1, batch_size=1)
    seen = {}
    for name in ("fedavg", "scaffold", "ditto", "pfedgraph"):
        fed = QuadraticFederation(tasks, build_algorithm(name), train, seed=3)
        seen[name] = [rec.sampled for rec in fed.run(6, participation=0.5)]
    assert all(v == seen["fedavg"] for v in seen.values())
    assert seen["fedavg"] == [sample_clients(3, r, POP, 0.5) for r in range(6)]
