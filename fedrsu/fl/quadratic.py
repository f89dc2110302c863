"""Quadratic client objectives with known federated answers, trained through the same
client phases, local loop and round loop as the scene-flow models.

Client i minimises f_i(x) = 1/2 (x - b_i)^T diag(a_i) (x - b_i) with a deterministic
gradient (one "mini-batch" per local step). The optimum of sum_i p_i f_i is
x* = (sum_i p_i a_i b_i) / (sum_i p_i a_i) per coordinate, while FedAvg with local steps
converges elsewhere when curvatures or step counts differ (client drift, Karimireddy et al.
2020; objective inconsistency, Wang et al. 2020). Used by the algorithm tests and
``bench/algorithms.py``; useful to check a new algorithm before running it on LiDAR data.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Mapping

import numpy as np
import torch
from torch import nn

from fedrsu.common import params as P
from fedrsu.fl.algorithm import Algorithm
from fedrsu.fl.client import FLClient
from fedrsu.config import TrainConfig
from fedrsu.fl.execution import InProcessExecutor
from fedrsu.fl.round import RoundRecord, ServerState, run_round
from fedrsu.fl.server_opt import ServerOptimizer
from fedrsu.config.stragglers import StragglerConfig
from fedrsu.config.compression import CompressionConfig
from fedrsu.fl.compression.transport import CompressingExecutor, check_compression


class QuadraticModel(nn.Module):
    """x = concat(body.w, head.w); ``head.`` is the declared personal head; ``body.seen`` a
    float buffer counting mini-batches (averaged like BatchNorm statistics, never optimised)."""

    head_prefixes = ("head.",)

    def __init__(self, dim: int, head_dim: int = 0):
        super().__init__()
        self.body = nn.Module()
        self.body.w = nn.Parameter(torch.zeros(dim))
        self.body.register_buffer("seen", torch.zeros(()))
        self.head = nn.Module()
        self.head.w = nn.Parameter(torch.zeros(head_dim))

    def vector(self) -> torch.Tensor:
        return torch.cat([self.body.w, self.head.w])


@dataclass
class QuadraticTask:
    curvature: np.ndarray  # a_i (positive)
    optimum: np.ndarray  # b_i
    num_samples: int = 1  # FedAvg weight n_i
    steps_per_epoch: int = 1  # local steps per epoch

    def batches_per_epoch(self, batch_size: int) -> int:
        return self.steps_per_epoch

    def epoch(self, batch_size: int, rng: np.random.Generator) -> Iterator[None]:
        return iter([None] * self.steps_per_epoch)

    def loss(self, model: QuadraticModel, batch: None) -> tuple[torch.Tensor, dict[str, float]]:
        x = model.vector()
        a = torch.as_tensor(self.curvature, dtype=x.dtype)
        b = torch.as_tensor(self.optimum, dtype=x.dtype)
        with torch.no_grad():
            model.body.seen += 1
        return 0.5 * (a * (x - b) ** 2).sum(), {}

    def value(self, x: np.ndarray) -> float:
        return float(0.5 * (self.curvature * (np.asarray(x) - self.optimum) ** 2).sum())


def global_optimum(tasks: Mapping[str, QuadraticTask], weights: Mapping[str, float] | None = None) -> np.ndarray:
    """argmin sum_i p_i f_i (p_i = ``weights``, default the sample counts)."""
    w = {c: (weights or {}).get(c, float(t.num_samples)) for c, t in tasks.items()}
    num = sum(w[c] * t.curvature * t.optimum for c, t in tasks.items())
    den = sum(w[c] * t.curvature for c, t in tasks.items())
    return num / den


def vector(params: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(params["body.w"]), np.asarray(params["head.w"])])


class QuadraticFederation:
    """A server and in-process clients on quadratic objectives, run through ``run_round``."""

    def __init__(self, tasks: Mapping[str, QuadraticTask], algorithm: Algorithm, train_cfg: TrainConfig,
                 head_dim: int = 0, seed: int = 0, init: np.ndarray | None = None,
                 compression: CompressionConfig | None = None):
        dims = {len(t.optimum) for t in tasks.values()}
        if len(dims) != 1:
            raise ValueError(f"all client optima must have one dimension, got {sorted(dims)}")
        dim = dims.pop() - head_dim
        self.tasks, self.algorithm, self.seed = dict(tasks), algorithm, seed
        model = QuadraticModel(dim, head_dim)
        if init is not None:
            with torch.no_grad():
                model.body.w.copy_(torch.as_tensor(init[:dim]))
                model.head.w.copy_(torch.as_tensor(init[dim:]))
        params = P.get_params(model)
        self.clients = {c: FLClient(c, QuadraticModel(dim, head_dim), t, algorithm, train_cfg, seed, compression)
                        for c, t in self.tasks.items()}
        codecs = None if compression is None else check_compression(compression, algorithm)
        self.executor = InProcessExecutor(self.clients)
        self.wire = None if codecs is None else CompressingExecutor(self.executor, codecs, seed)  # fl.compression
        trainable = {k for k, _ in model.named_parameters()}
        self.state = ServerState(params=params, optimizer=ServerOptimizer(algorithm.server_opt, params, trainable))

    def run(self, rounds: int, participation: float = 1.0, stragglers: StragglerConfig | None = None) -> list[RoundRecord]:
        return [run_round(self.state, self.algorithm, self.wire or self.executor, list(self.tasks), seed=self.seed,
                          participation=participation, stragglers=stragglers, wire=self.wire) for _ in range(rounds)]

    @property
    def x(self) -> np.ndarray:
        return vector(self.state.params)

    def personal_x(self, client_id: str) -> np.ndarray:
        """The client's personalised model as a vector (its evaluation model)."""
        module = self.clients[client_id].eval_module(self.state.params, personal=True)
        return vector(P.get_params(module))
