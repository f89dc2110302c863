"""THE round loop (paper Sec. III-C): sample -> straggler plan -> distribute -> client work
-> aggregate -> server step -> server hooks. Every algorithm and both executors go through
``run_round``; stragglers are simulated on a seeded clock (:mod:`fedrsu.fl.stragglers`).

A client asked to train that returns no update is dropped from the round, not the run; but a
client that keeps failing would leave an N-1 client result that looks like an N-client one, so
:class:`ClientFailures` tallies every client's rounds and fails the run (:class:`ClientFailuresError`)
by the rule documented there."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithm import Algorithm, ServerContext
from fedrsu.fl.execution import ClientExecutor
from fedrsu.fl.participation import clients_per_round, sample_clients
from fedrsu.fl.protocol import PlainProtocol, ProtocolRound, RoundProtocol, stage_call
from fedrsu.fl.server_opt import ServerOptimizer
from fedrsu.config.stragglers import StragglerConfig
from fedrsu.fl.stragglers import RoundPlan, plan_round
from fedrsu.fl.traces import TraceBook
from fedrsu.fl.wire import ClientFailure, ClientUpdate, PlainWire, WireSizes


class AllClientsFailed(RuntimeError):
    """Every client asked to train failed in a round; the run stops, checkpoints stay.
    ``deterministic``: every failure was an error raised by the client's own code (a retry repeats it)."""

    def __init__(self, message: str, deterministic: bool = False):
        super().__init__(message)  # args == (message,): pickles (and crosses Ray) with its attribute
        self.deterministic = deterministic


class ClientFailuresError(RuntimeError):
    """A client failed too many of the rounds it was asked to train (:class:`ClientFailures`); the message
    names the client, its failed rounds and its last reason. ``failures``: the tally, this round included;
    ``deterministic``: every counted failure was an error raised by the client's own code."""

    def __init__(self, message: str, failures: "ClientFailures | None" = None, deterministic: bool = False):
        super().__init__(message)  # args == (message,): pickles (and crosses Ray) with its attributes
        self.failures = failures
        self.deterministic = deterministic


@dataclass
class ClientTally:
    """One client's rounds: asked to train, failed (errors and runtime faults), late (missed the real deadline)."""

    asked: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    late: list[int] = field(default_factory=list)
    causes: list[str] = field(default_factory=list)  # the cause of each failed round
    last_round: int | None = None  # the last round it failed or was late in, and why
    last_reason: str = ""


class ClientFailures:
    """Every client's rounds asked / failed, every drop with its reason, and the rule that fails a run.

    Counted: rounds in which the client was asked to train and returned no update because its code
    raised or its actor died (a missed real round deadline, ``runtime.round_timeout_s``, is the deadline
    doing its job: listed, not counted; clients the straggler policy never trained are not asked).
    With ``a`` rounds asked, ``f`` of them failed and ``left`` rounds still to run, after each round a
    client fails the run when

    1. ``f == a >= 2``: it failed every round it was asked, twice or more (a client that always fails is
       caught in round 1 when asked every round, at its second ask otherwise);
    2. ``f > share * (a + left)``: more than ``share`` of its rounds failed even if it succeeds in every
       round left (certain; after the last round this is ``f / a > share``);
    3. after the last round, ``f == a >= 1``: it failed every round it was asked, even once.

    So ``share=0`` tolerates no failure; ``share=1`` only the all-rounds rules; with ``share=0.5`` a client
    failing 1 of 3 rounds passes, 2 of 3 fails.
    """

    def __init__(self, max_share: float, rounds: int):
        self.max_share, self.rounds = max_share, rounds
        self.clients: dict[str, ClientTally] = {}
        self.drops: list[tuple[int, str, str, str]] = []  # (round, client, cause, reason)

    @classmethod
    def from_history(cls, history: list[dict[str, Any]], max_share: float, rounds: int) -> "ClientFailures":
        """The tally of a run's metric history (each round's :data:`~fedrsu.common.tracking_schema.PARTICIPANTS`):
        for a checkpoint written before the tally was part of it. Rounds recorded without their causes count
        every failure of a client asked to train as a runtime fault."""
        out = cls(max_share, rounds)
        for m in history:
            p = m.get(S.PARTICIPANTS)
            if p is not None:
                asked = set(p["asked"])
                causes = p.get("causes") or {c: S.CAUSE_FAULT if c in asked else S.CAUSE_NOT_TRAINED for c in p["dropped"]}
                out.add(int(m[S.ROUND]), p["asked"], p["dropped"], causes)
        return out

    def add(self, round_idx: int, asked: list[str], dropped: dict[str, str], causes: dict[str, str]) -> None:
        """One round: the clients asked to train, and every client dropped with its reason and its cause
        (a :class:`~fedrsu.fl.wire.FailureCause`, or ``not trained`` for a drop of the straggler plan)."""
        for c in asked:
            t = self.clients.setdefault(c, ClientTally())
            t.asked.append(round_idx)
            if c in dropped:
                cause = str(causes[c])
                if cause == S.CAUSE_LATE:
                    t.late.append(round_idx)
                elif cause in S.COUNTED_CAUSES:  # stale or off line: listed, not counted
                    t.failed.append(round_idx)
                    t.causes.append(cause)
                t.last_round, t.last_reason = round_idx, dropped[c]
        for c, reason in dropped.items():
            self.drops.append((round_idx, c, str(causes[c]), reason))

    def state_dict(self) -> dict[str, Any]:
        """The tally as plain data (part of the experiment's checkpoint)."""
        return {"clients": {c: dataclasses.asdict(t) for c, t in self.clients.items()},
                "drops": [list(d) for d in self.drops]}

    @classmethod
    def from_state(cls, state: dict[str, Any], max_share: float, rounds: int) -> "ClientFailures":
        out = cls(max_share, rounds)
        out.clients = {c: ClientTally(**t) for c, t in state["clients"].items()}
        out.drops = [tuple(d) for d in state["drops"]]
        return out

    def violations(self, rounds_left: int) -> dict[str, str]:
        """Clients that fail the run now (by the rule above), each with why."""
        out = {}
        for c, t in self.clients.items():
            a, f = len(t.asked), len(t.failed)
            if f == 0:
                continue
            if f == a and (a >= 2 or rounds_left == 0):
                out[c] = "every round it was asked"
            elif f > self.max_share * (a + rounds_left):
                out[c] = f"more than fl.max_client_failure_share={self.max_share:g} of its rounds"
        return out

    def check(self, round_idx: int) -> None:
        """Raise :class:`ClientFailuresError` if a client fails the run after round ``round_idx``."""
        bad = self.violations(rounds_left=max(0, self.rounds - round_idx - 1))
        if not bad:
            return
        parts = []
        for c, why in bad.items():
            t = self.clients[c]
            rounds = ", ".join(map(str, t.failed))
            parts.append(f"client '{c}' failed {len(t.failed)} of the {len(t.asked)} rounds it was asked to train "
                         f"(rounds {rounds}; {why}); last reason (round {t.last_round}): {t.last_reason}")
        deterministic = all(cause == S.CAUSE_ERROR for c in bad for cause in self.clients[c].causes)
        raise ClientFailuresError(
            f"after round {round_idx}: " + "; ".join(parts) + " [fix the client's data, leave it out of data.clients, "
            "or allow more failures with fl.max_client_failure_share]", self, deterministic)

    def rows(self) -> list[dict[str, Any]]:
        """:data:`~fedrsu.common.tracking_schema.CLIENT_FAILURES_TABLE` rows, one per client asked at least once."""
        return [{"client": c, "asked": len(t.asked), "failed": len(t.failed), "late": len(t.late),
                 "failed_rounds": list(t.failed), "last_round": "" if t.last_round is None else t.last_round,
                 "last_reason": t.last_reason} for c, t in sorted(self.clients.items())]

    def drop_rows(self) -> list[dict[str, Any]]:
        """:data:`~fedrsu.common.tracking_schema.DROPPED_TABLE` rows, one per (round, dropped client)."""
        return [dict(zip(S.DROPPED_COLUMNS, d)) for d in sorted(self.drops, key=lambda d: (d[0], d[1]))]

    def tables(self) -> dict[str, str]:
        """Artifact path -> CSV text of both tables."""
        return {S.CLIENT_FAILURES_TABLE: S.write_table(S.CLIENT_FAILURES_COLUMNS, self.rows()),
                S.DROPPED_TABLE: S.write_table(S.DROPPED_COLUMNS, self.drop_rows())}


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
    protocol: dict[str, float] = field(default_factory=dict)  # the round protocol's metrics (fl.privacy: privacy/*, its cost)
    causes: dict[str, str] = field(default_factory=dict)  # dropped client -> a FailureCause value, or "not trained"

    @property
    def asked(self) -> list[str]:
        """The clients asked to train this round (sampled and kept by the straggler plan)."""
        return list(self.client_bytes_down)

    @property
    def failed(self) -> dict[str, str]:
        """Clients asked to train that returned no update, with why (a subset of ``dropped``)."""
        return {c: why for c, why in self.dropped.items() if c in self.client_bytes_down}

    def participants(self) -> dict[str, Any]:
        """The round's :data:`~fedrsu.common.tracking_schema.PARTICIPANTS` entry (what :class:`ClientFailures` reads)."""
        return {"asked": self.asked, "dropped": dict(self.dropped), "causes": dict(self.causes)}

    def metrics(self) -> dict[str, float]:
        per_client = {S.comm_client_bytes(c, way): float(n) for way, d in
                      (("down", self.client_bytes_down), ("up", self.client_bytes_up)) for c, n in d.items()}
        return {**per_client,
            S.TRAIN_LOSS: self.loss, **{S.train_part(k): v for k, v in self.loss_parts.items()},
            S.PARTICIPATION_SAMPLED: len(self.sampled), S.PARTICIPATION_ARRIVED: len(self.arrived),
            S.PARTICIPATION_DROPPED: len(self.dropped), S.PARTICIPATION_PARTIAL: len(self.partial),
            S.PARTICIPATION_FAILED: len(self.failed),
            S.COMM_BYTES_DOWN: self.bytes_down, S.COMM_BYTES_UP: self.bytes_up, S.TIME_ROUND_S: self.duration_s,
            S.TIME_SIM_ROUND_S: self.sim_duration_s, S.TIME_SIM_CLOCK_S: self.sim_clock_s, **self.protocol,
        }


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _mean_parts(updates: list[ClientUpdate]) -> dict[str, float]:
    names = sorted({k for u in updates for k in u.loss_parts})
    return {k: _mean([u.loss_parts[k] for u in updates if k in u.loss_parts]) for k in names}


@dataclass
class RoundOutcome:
    """A round's clients after they worked: updates, and every drop with its reason and cause."""

    updates: list[ClientUpdate]
    dropped: dict[str, str]
    causes: dict[str, str]


def _outcome(training: list[str], results: dict[str, ClientUpdate | ClientFailure], plan: RoundPlan) -> RoundOutcome:
    updates = [results[c] for c in training if isinstance(results.get(c), ClientUpdate)]
    dropped, causes = dict(plan.dropped), {c: S.CAUSE_NOT_TRAINED for c in plan.dropped}
    for c in training:
        got = results.get(c)
        if not isinstance(got, ClientUpdate):
            failure = got if isinstance(got, ClientFailure) else ClientFailure.missing(c)
            dropped[c], causes[c] = failure.reason, failure.cause.value
    return RoundOutcome(updates, dropped, causes)


def _work(executor: ClientExecutor, protocol: RoundProtocol, r: int, training: list[str], dist, plan: RoundPlan,
          state: ServerState) -> tuple[ProtocolRound, dict[str, ClientUpdate | ClientFailure]]:
    """The round protocol's stages before training, the fits, and the uploads it refuses."""
    proto = protocol.open_round(r, training, dist.shared, frozenset(state.optimizer.keys), state.hook_state)
    results: dict[str, ClientUpdate | ClientFailure] = dict(proto.prepare(stage_call(executor, protocol.stage_timeout_s)))
    fitting = [c for c in training if c not in results]
    if fitting:
        results.update(executor.fit(r, fitting, dist, plan.partial))
    results.update(proto.accept({c: u for c, u in results.items() if isinstance(u, ClientUpdate)}))
    return proto, results


def _check(outcome: RoundOutcome, training: list[str], failures: ClientFailures | None, r: int) -> None:
    """Add the round to the run's tally (which may fail the run); a round where every client failed ends it."""
    if failures is not None:
        failures.add(r, training, outcome.dropped, outcome.causes)
        failures.check(r)
    if training and not outcome.updates:
        raise AllClientsFailed(f"round {r}: every client asked to train failed: {outcome.dropped}",
                               all(outcome.causes[c] == S.CAUSE_ERROR for c in training))


def run_round(
    state: ServerState,
    algorithm: Algorithm,
    executor: ClientExecutor,
    population: tuple[str, ...] | list[str],
    *,
    seed: int,
    participation: float,
    stragglers: StragglerConfig | None = None,
    failures: ClientFailures | None = None,
    protocol: RoundProtocol | None = None,
    trace: TraceBook | None = None,
    wire: WireSizes | None = None,
) -> RoundRecord:
    """Run round ``state.round``. ``failures``: the run's tally; this round is added to it and a client that
    fails the run by its rule raises :class:`ClientFailuresError` before the round changes ``state``.
    ``protocol``: the run's round protocol (:mod:`fedrsu.fl.protocol`; ``fl.privacy``), plain when None.
    ``trace``: availability and bandwidth over the simulated clock (``fl.stragglers.trace``), read at the round's start.
    ``wire``: what a payload costs on the wire (``fl.compression``'s encoded sizes), float32 weights when None."""
    t0 = time.perf_counter()
    r = state.round
    strag = stragglers or StragglerConfig()
    sampled = sample_clients(seed, r, population, participation, strag.sampling_factor)
    missing = [c for c in sampled if c not in state.planned_steps]
    if missing:
        state.planned_steps.update(executor.planned_steps(missing))
    dist = algorithm.distribute(state.params, sampled, state.hook_state, state.broadcast)
    wire = wire or PlainWire()
    down = {c: wire.down_nbytes(dist.params_for(c)) + sum(P.nbytes(v) for v in dist.extras.values()) for c in sampled}
    up = {c: wire.up_nbytes(dist.params_for(c)) + sum(wire.up_nbytes(v) for v in dist.extras.values()) for c in sampled}
    plan = plan_round(strag, seed, r, sampled, state.planned_steps, down, up,
                      keep=clients_per_round(len(population), participation), clock_s=state.sim_clock_s, trace=trace)
    training = [c for c in sampled if c in plan.train]
    proto, results = _work(executor, protocol or PlainProtocol(), r, training, dist, plan, state)
    outcome = _outcome(training, results, plan)
    _check(outcome, training, failures, r)
    updates = outcome.updates
    new_params = state.params
    if any(u.params is not None for u in updates):
        aggregated = proto.aggregate(updates, state.params,
                                     lambda: algorithm.aggregate(updates, state.params, frozenset(state.optimizer.keys)))
        new_params = state.optimizer.step(state.params, aggregated)
    apply_server_hooks(state, algorithm, r, new_params, updates, population, {c: dist.params_for(c) for c in training})
    state.round = r + 1
    state.sim_clock_s += plan.duration_s
    arrived = [u.client_id for u in updates]
    return RoundRecord(
        round=r, sampled=list(sampled), arrived=arrived, dropped=outcome.dropped, causes=outcome.causes,
        loss=_mean([u.loss for u in updates]), loss_parts=_mean_parts(updates), bytes_down=sum(down[c] for c in training),
        bytes_up=sum(u.nbytes for u in updates), client_steps={u.client_id: u.steps for u in updates},
        duration_s=time.perf_counter() - t0, partial=plan.partial,
        arrival_s={c: t for c, t in plan.arrival_s.items() if c in arrived},
        sim_duration_s=plan.duration_s, sim_clock_s=state.sim_clock_s,
        client_bytes_down={c: down[c] for c in training}, client_bytes_up={u.client_id: u.nbytes for u in updates},
        protocol={**proto.metrics(), **wire.round_metrics(updates)},
    )


def apply_server_hooks(state: ServerState, algorithm: Algorithm, r: int, new_params: P.Params, updates: list[ClientUpdate],
                  population, sent: dict[str, P.Params]) -> None:
    """Make ``new_params`` the server's, after the algorithm's server hooks (SCAFFOLD's c, FedDyn's h, pFedGraph's
    graph; ``sent``: the weights each updating client received)."""
    sctx = ServerContext(r, state.params, new_params, updates, state.hook_state, dict(state.broadcast), len(population),
                         frozenset(state.optimizer.keys), sent)
    if updates:
        for hook in algorithm.server_hooks:
            hook.after_aggregate(sctx)
    state.params, state.broadcast = sctx.new_params, sctx.broadcast
