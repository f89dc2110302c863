"""fl.compression on the quadratic task with known answers (fedrsu.fl.quadratic): a compressed FedAvg reaches
the uncompressed one's optimum, and top-k needs error feedback to reach it (tests/test_compression_codecs.py tests
the codecs themselves)."""
import numpy as np
import pytest

from fedrsu.config import TrainConfig
from fedrsu.config.compression import CompressionConfig
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.fl.compression.params import RESIDUAL_KEY
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask, global_optimum

DIM = 10


def tasks(clients: str = "abcd") -> dict[str, QuadraticTask]:
    """Heterogeneous optima and curvatures, one local step: FedAvg's limit is the global optimum."""
    rng = np.random.default_rng(1)
    return {c: QuadraticTask(rng.uniform(0.5, 2.0, DIM), rng.normal(0, 3, DIM), num_samples=1, steps_per_epoch=1)
            for c in clients}


def run(compression: CompressionConfig | None, rounds: int, lr: float) -> QuadraticFederation:
    fed = QuadraticFederation(tasks(), build_algorithm("fedavg"), TrainConfig(optimizer="sgd", lr=lr, batch_size=1),
                              compression=compression)
    fed.run(rounds)
    return fed


def test_fp16_uploads_with_error_feedback_reach_the_global_optimum():
    fed = run(CompressionConfig("fp16", error_feedback=True), 150, 0.1)
    np.testing.assert_allclose(fed.x, global_optimum(tasks()), atol=1e-3)
    for client in fed.clients.values():  # the residual is each client's own state: what fp16 lost of its last update
        residual = client.state[RESIDUAL_KEY]["body.w"]
        assert 0 < np.abs(residual).max() < 1e-3


@pytest.mark.slow
def test_topk_needs_error_feedback_to_reach_the_optimum():
    """Top-k of 1 in 10 coordinates: without feedback each client sends only its largest coordinate and FedAvg
    settles at a biased point; with error feedback the rest is sent later and it ends where float32 FedAvg does."""
    opt, lr, rounds = global_optimum(tasks()), 0.01, 300
    plain = run(None, rounds, lr).x
    fed = run(CompressionConfig("topk:0.1", error_feedback=True), rounds, lr)
    without = run(CompressionConfig("topk:0.1"), rounds, lr).x
    assert np.linalg.norm(fed.x - plain) < 0.25 and np.linalg.norm(plain - opt) < 0.25
    assert np.linalg.norm(without - opt) > 2.0
