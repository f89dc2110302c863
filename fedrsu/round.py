"""THE round loop (paper Sec. III-C): sample -> straggler plan -> distribute -> client work
-> aggregate -> server step -> server hooks. Every algorithm and both executors go through
``run_round``; stragglers are simulated on a seeded clock (:mod:`fedrsu.stragglers`)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fedrsu import params as P
from fedrsu import tracking_schema as S
from fedrsu.algorithm import Algorithm, ServerContext
from fedrsu.execution import ClientExecutor
from fedrsu.participation import clients_per_round, sample_clients
from fedrsu.server_opt import ServerOptimizer
from fedrsu.stragglers import StragglerConfig, plan_round
from fedrsu.wire import ClientFailure, ClientUpdate


class AllClientsFailed(RuntimeError):
    """Every client asked to train failed in a round; the run stops, checkpoints stay."""


@dataclass
class ServerState:
    params: P.Params
    optimizer: ServerOptimizer
    round: int = 0  # next round to run
    hook_state: dict[str, Any] = field(default_factory=dict)
    broadcast: dict[str, P.Params] = field(default_factory=dict)
    sim_clock_s: float = 0.0  # simulated time since the run started
    planned_steps: dict[str, int] = field(default_factory=dict)  # cache: full local work per client


@dataclass
class RoundRecord:
    """What happened in one round: who was sampled, who trained, who arrived, who was dropped and why."""

    round: int
    sampled: list[str]
    arrived: list[str]
    dropped: dict[str, str]  # client -> reason (unavailable, late, over-selected, failed)
    loss: float
    loss_parts: dict[str, float]  # mean of each named loss term over the arrived clients
    bytes_down: int
    bytes_up: int
    client_steps: dict[str, int]
    duration_s: float
    partial: dict[str, int] = field(default_factory=dict)  # client -> mini-batch budget (partial work)
    arrival_s: dict[str, float] = field(default_factory=dict)  # simulated finishing time per trained client
    sim_duration_s: float = 0.0
    sim_clock_s: float = 0.0  # simulated time at the end of this round
    client_bytes_down: dict[str, int] = field(default_factory=dict)  # per trained client: weights + extras sent
    client_bytes_up: dict[str, int] = field(default_factory=dict)  # per arrived client: its upload

    def metrics(self) -> dict[str, float]:
        per_client = {S.comm_client_bytes(c, way): float(n) for way, d in
                      (("down", self.client_bytes_down), ("up", self.client_bytes_up)) for c, n in d.items()}
        return {**per_client,
            S.TRAIN_LOSS: self.loss, **{S.train_part(k): v for k, v in self.loss_parts.items()},
            S.PARTICIPATION_SAMPLED: len(self.sampled), S.PARTICIPATION_ARRIVED: len(self.arrived),
            S.PARTICIPATION_DROPPED: len(self.dropped), S.PARTICIPATION_PARTIAL: len(self.partial),
            S.COMM_BYTES_DOWN: self.bytes_down, S.COMM_BYTES_UP: self.bytes_up, S.TIME_ROUND_S: self.duration_s,
            S.TIME_SIM_ROUND_S: self.sim_duration_s, S.TIME_SIM_CLOCK_S: self.sim_clock_s,
        }


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _mean_parts(updates: list[ClientUpdate]) -> dict[str, float]:
    names = sorted({k for u in updates for k in u.loss_parts})
    return {k: _mean([u.loss_parts[k] for u in updates if k in u.loss_parts]) for k in names}


def run_round(
    state: ServerState,
    algorithm: Algorithm,
    executor: ClientExecutor,
    population: tuple[str, ...] | list[str],
    *,
    seed: int,
    participation: float,
    stragglers: StragglerConfig | None = None,
) -> RoundRecord:
    t0 = time.perf_counter()
    r = state.round
    strag = stragglers or StragglerConfig()
    sampled = sample_clients(seed, r, population, participation, strag.sampling_factor)
    missing = [c for c in sampled if c not in state.planned_steps]
    if missing:
        state.planned_steps.update(executor.planned_steps(missing))
    dist = algorithm.distribute(state.params, sampled, state.hook_state, state.broadcast)
    down = {c: P.nbytes(dist.params_for(c)) + sum(P.nbytes(v) for v in dist.extras.values()) for c in sampled}
    plan = plan_round(strag, seed, r, sampled, state.planned_steps, down, down,
                      keep=clients_per_round(len(population), participation))
    training = [c for c in sampled if c in plan.train]
    results = executor.fit(r, training, dist, plan.partial) if training else {}
    updates = [results[c] for c in training if isinstance(results.get(c), ClientUpdate)]
    dropped = dict(plan.dropped)
    for c in training:
        if not isinstance(results.get(c), ClientUpdate):
            dropped[c] = results[c].reason if isinstance(results.get(c), ClientFailure) else "no result"
    if training and not updates:
        raise AllClientsFailed(f"round {r}: every client asked to train failed: {dropped}")
    new_params = state.params
    if any(u.params is not None for u in updates):
        aggregated = algorithm.aggregate(updates, state.params, frozenset(state.optimizer.keys))
        new_params = state.optimizer.step(state.params, aggregated)
    sctx = ServerContext(r, state.params, new_params, updates, state.hook_state, dict(state.broadcast), len(population),
                         frozenset(state.optimizer.keys), {c: dist.params_for(c) for c in training})
    if updates:
        for hook in algorithm.server_hooks:
            hook.after_aggregate(sctx)
    state.params, state.broadcast = sctx.new_params, sctx.broadcast
    state.round = r + 1
    state.sim_clock_s += plan.duration_s
    arrived = [u.client_id for u in updates]
    return RoundRecord(
        round=r, sampled=list(sampled), arrived=arrived, dropped=dropped,
        loss=_mean([u.loss for u in updates]), loss_parts=_mean_parts(updates), bytes_down=sum(down[c] for c in training),
        bytes_up=sum(u.nbytes for u in updates), client_steps={u.client_id: u.steps for u in updates},
        duration_s=time.perf_counter() - t0, partial=plan.partial,
        arrival_s={c: t for c, t in plan.arrival_s.items() if c in arrived},
        sim_duration_s=plan.duration_s, sim_clock_s=state.sim_clock_s,
        client_bytes_down={c: down[c] for c in training}, client_bytes_up={u.client_id: u.nbytes for u in updates},
    )
