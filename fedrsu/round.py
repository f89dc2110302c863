"""THE round loop (paper Sec. III-C): sample -> distribute -> client work -> aggregate ->
server step -> server hooks. Every algorithm and both executors go through ``run_round``."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fedrsu import params as P
from fedrsu.algorithm import Algorithm, ServerContext
from fedrsu.execution import ClientExecutor, ClientFailure, ClientUpdate
from fedrsu.participation import sample_clients
from fedrsu.server_opt import ServerOptimizer


class AllClientsFailed(RuntimeError):
    """No sampled client returned an update in a round; the run stops, checkpoints stay."""


@dataclass
class ServerState:
    params: P.Params
    optimizer: ServerOptimizer
    round: int = 0  # next round to run
    hook_state: dict[str, Any] = field(default_factory=dict)
    broadcast: dict[str, P.Params] = field(default_factory=dict)


@dataclass
class RoundRecord:
    round: int
    sampled: list[str]
    arrived: list[str]
    dropped: dict[str, str]  # client -> reason
    loss: float
    chamfer: float
    smoothness: float
    bytes_down: int
    bytes_up: int
    client_steps: dict[str, int]
    duration_s: float

    def metrics(self) -> dict[str, float]:
        return {
            "train/loss": self.loss, "train/chamfer": self.chamfer, "train/smoothness": self.smoothness,
            "participation/sampled": len(self.sampled), "participation/arrived": len(self.arrived),
            "participation/dropped": len(self.dropped), "comm/bytes_down": self.bytes_down,
            "comm/bytes_up": self.bytes_up, "time/round_s": self.duration_s,
        }


def run_round(
    state: ServerState,
    algorithm: Algorithm,
    executor: ClientExecutor,
    population: tuple[str, ...] | list[str],
    *,
    seed: int,
    participation: float,
) -> RoundRecord:
    t0 = time.perf_counter()
    r = state.round
    sampled = sample_clients(seed, r, population, participation)
    dist = algorithm.distribute(state.params, sampled, state.hook_state, state.broadcast)
    results = executor.fit(r, sampled, dist, {})
    updates = [results[c] for c in sampled if isinstance(results.get(c), ClientUpdate)]
    dropped = {c: (results[c].reason if isinstance(results.get(c), ClientFailure) else "no result") for c in sampled
               if not isinstance(results.get(c), ClientUpdate)}
    if not updates:
        raise AllClientsFailed(f"round {r}: every sampled client failed: {dropped}")
    new_params = state.params
    if any(u.params is not None for u in updates):
        new_params = state.optimizer.step(state.params, algorithm.aggregate(updates, state.params))
    sctx = ServerContext(r, state.params, new_params, updates, state.hook_state, dict(state.broadcast), len(population))
    for hook in algorithm.server_hooks:
        hook.after_aggregate(sctx)
    bytes_down = sum(P.nbytes(dist.params_for(c)) + sum(P.nbytes(v) for v in dist.extras.values()) for c in sampled)
    state.params, state.broadcast = sctx.new_params, sctx.broadcast
    state.round = r + 1
    return RoundRecord(
        round=r, sampled=list(sampled), arrived=[u.client_id for u in updates], dropped=dropped,
        loss=float(np.mean([u.loss for u in updates])), chamfer=float(np.mean([u.chamfer for u in updates])),
        smoothness=float(np.mean([u.smoothness for u in updates])), bytes_down=bytes_down,
        bytes_up=sum(u.nbytes for u in updates), client_steps={u.client_id: u.steps for u in updates},
        duration_s=time.perf_counter() - t0,
    )
