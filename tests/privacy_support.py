"""Shared by the fl.privacy tests: quadratic federations driven through the real round loop with a
privacy mechanism, and an in-process executor that records what the server receives."""
from __future__ import annotations

from typing import Any

import numpy as np

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import TrainConfig
from fedrsu.fl.execution import InProcessExecutor
from fedrsu.config.privacy import PrivacyConfig
from fedrsu.fl.privacy.server import PrivateAggregation
from fedrsu.fl.protocol import PROTOCOL_STEP
from fedrsu.fl.quadratic import QuadraticFederation, QuadraticTask
from fedrsu.fl.round import run_round
from fedrsu.fl.wire import ClientFailure, ClientUpdate, FailureCause

SGD = TrainConfig(optimizer="sgd", lr=0.1, batch_size=1, local_epochs=1.0)


class RecordingExecutor(InProcessExecutor):
    """The in-process executor, keeping every reply the server got: fits and protocol stages."""

    def __init__(self, clients):
        super().__init__(clients)
        self.fits: list[dict[str, Any]] = []
        self.stages: list[tuple[str, dict[str, Any], dict[str, Any]]] = []  # (stage, payloads, replies)
        self.trained: dict[str, dict[str, np.ndarray]] = {}  # the weights each client trained last (never sent)

    def fit(self, round_idx, client_ids, distribution, max_steps):
        out = super().fit(round_idx, client_ids, distribution, max_steps)
        self.fits.append(dict(out))  # a copy: the round loop updates its results in place
        for c in client_ids:
            self.trained[c] = {k: v.detach().numpy().copy() for k, v in self._clients[c].model.state_dict().items()}
        return out

    def client_call(self, client_ids, method, args=None, timeout_s=None):
        out = super().client_call(client_ids, method, args, timeout_s)
        if method == PROTOCOL_STEP:
            requests = {c: a[0] for c, a in (args or {}).items()}
            stage = next(iter(requests.values())).stage if requests else ""
            self.stages.append((stage, requests, out))
        return out


def quadratic(n: int = 4, dim: int = 6, samples: list[int] | None = None, seed: int = 0, steps: int = 3,
              algorithm: str = "fedavg", hparams: dict | None = None, prefix: str = "c") -> QuadraticFederation:
    """n quadratic clients ``<prefix><i>`` (different optima and curvatures) with a recording executor."""
    rng = np.random.default_rng(seed)
    tasks = {f"{prefix}{i}": QuadraticTask(rng.uniform(0.5, 2.0, dim), rng.normal(0.0, 2.0, dim),
                                    num_samples=(samples[i] if samples else 1), steps_per_epoch=steps)
             for i in range(n)}
    fed = QuadraticFederation(tasks, build_algorithm(algorithm, hparams or {}), SGD, seed=seed)
    fed.executor = RecordingExecutor(fed.clients)
    return fed


def privacy(data: dict | None = None) -> PrivacyConfig:
    from fedrsu.common.configtools import from_dict

    return from_dict(PrivacyConfig, data or {}, "fl.privacy")


def run_private(fed: QuadraticFederation, cfg: PrivacyConfig | None, rounds: int = 1, participation: float = 1.0,
                stragglers=None, total_rounds: int | None = None):
    """``rounds`` rounds of ``fed`` through ``run_round`` with ``cfg``'s mechanism as its protocol (None: plain)."""
    mech = None if cfg is None else PrivateAggregation(cfg, len(fed.tasks), participation, total_rounds or rounds,
                                                       fed.seed, stragglers.sampling_factor if stragglers else 1.0)
    return [run_round(fed.state, fed.algorithm, fed.executor, list(fed.tasks), seed=fed.seed,
                      participation=participation, stragglers=stragglers, protocol=mech) for _ in range(rounds)]


class FaultyClient:
    """A real client whose protocol replies pass through ``alter(client, stage, reply)``: a faulty participant."""

    def __init__(self, client, alter):
        self.client, self.alter = client, alter

    def __getattr__(self, name):
        return getattr(self.client, name)

    def protocol_step(self, request):
        return self.alter(self.client, request.stage, self.client.protocol_step(request))


def drop_after_fit(fed: QuadraticFederation, clients: set[str], reason: str = "late: no update within the deadline",
                   cause: FailureCause = FailureCause.LATE):
    """Make ``clients`` fail after training (after the protocol's key stages), as a missed deadline or a dead
    actor does on Ray: their masked inputs never arrive."""
    fit = fed.executor.fit

    def dropping(round_idx, client_ids, distribution, max_steps):
        out = fit(round_idx, client_ids, distribution, max_steps)
        return {c: ClientFailure(c, reason, cause) if c in clients else u for c, u in out.items()}

    fed.executor.fit = dropping


def uploads(ex: RecordingExecutor, round_pos: int = -1) -> dict[str, dict[str, np.ndarray]]:
    return {c: u.params for c, u in ex.fits[round_pos].items() if isinstance(u, ClientUpdate)}
