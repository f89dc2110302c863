"""The round-protocol seam: what happens around the fit, and how uploads become the aggregate.

The round loop (:func:`fedrsu.fl.round.run_round`) knows no privacy and no compression. Each round it asks
the run's :class:`RoundProtocol` to open a :class:`ProtocolRound` for the clients the straggler plan kept,
and goes through that round's four steps:

1. :meth:`ProtocolRound.prepare`: the stages before training (typed requests to the clients, through the
   executor's ``client_call``); the clients that failed a stage are dropped and do not train;
2. the clients train; each client's upload passes through the session its requests left on it
   (:class:`ClientSession`, e.g. DP's clip and noise, secure aggregation's mask);
3. :meth:`ProtocolRound.accept`: the uploads the protocol refuses (e.g. one that skipped its transform);
4. :meth:`ProtocolRound.aggregate`: the round's averaged weights for the server optimizer, or the
   algorithm's own aggregate.

:class:`PlainProtocol` is the identity (nothing before the fit, every upload accepted, the algorithm
aggregates); ``fl.privacy`` (:class:`fedrsu.fl.privacy.server.PrivateAggregation`) is the other, and
:func:`fedrsu.fl.experiment.round_protocol` picks a run's. A protocol also says when a run must stop early
(:meth:`RoundProtocol.stops_before`: a DP budget that the next round would overspend), which every run
loop asks through ``Experiment.done``. The pattern is Flower's strategy wrappers and TFF's aggregation
factories: the protocol composes with the algorithm, the loop does not know it.
"""
from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping, Protocol

from fedrsu.common import params as P
from fedrsu.fl.wire import ClientFailure, ClientUpdate

# call({client: request}) -> {client: reply or ClientFailure}: one protocol stage on the clients
StageCall = Callable[[Mapping[str, "ProtocolRequest"]], dict[str, Any]]
PROTOCOL_STEP = "protocol_step"  # the client method that runs a request (FLClient.protocol_step)


class ClientSession(Protocol):
    """What a protocol keeps on a client for the round in progress (never checkpointed)."""

    def transform_upload(self, round_idx: int, received: P.Params, trained: P.Params,
                         extras: Mapping[str, Any]) -> P.Params:
        """The upload that leaves the client instead of ``trained``."""
        ...


class ProtocolRequest(Protocol):
    """One stage of a protocol, sent to a client; ``stage`` names it (logs, tests)."""

    stage: ClassVar[str]

    def apply(self, session: ClientSession | None, client_id: str, num_samples: int) -> tuple[ClientSession | None, Any]:
        """Run on the client: its new session and the reply to the server."""
        ...


class ProtocolRound(Protocol):
    def prepare(self, call: StageCall) -> dict[str, ClientFailure]:
        """The stages before training; the clients that failed one (they do not train)."""
        ...

    def accept(self, updates: Mapping[str, ClientUpdate]) -> dict[str, ClientFailure]:
        """The uploads refused (their clients count as failed this round)."""
        ...

    def aggregate(self, updates: list[ClientUpdate], params: P.Params,
                  algorithm_aggregate: Callable[[], P.Params]) -> P.Params:
        """The round's averaged weights (the server optimizer steps from them)."""
        ...

    def metrics(self) -> dict[str, float]:
        ...


class RoundProtocol(Protocol):
    stage_timeout_s: float | None

    def open_round(self, round_idx: int, clients: list[str], params: P.Params, trainable: frozenset[str],
                   hook_state: dict[str, Any]) -> ProtocolRound:
        """The round of ``clients`` (nothing is sent yet: :meth:`ProtocolRound.prepare` does that)."""
        ...

    def stops_before(self, rounds_done: int) -> bool:
        """True when the run must end before round ``rounds_done`` (e.g. it would overspend a budget)."""
        ...


class PlainRound:
    """No stage, every upload, the algorithm's aggregate."""

    def prepare(self, call: StageCall) -> dict[str, ClientFailure]:
        return {}

    def accept(self, updates: Mapping[str, ClientUpdate]) -> dict[str, ClientFailure]:
        return {}

    def aggregate(self, updates, params, algorithm_aggregate):
        return algorithm_aggregate()

    def metrics(self) -> dict[str, float]:
        return {}


class PlainProtocol:
    """The identity protocol: the algorithm's round as it is."""

    stage_timeout_s = None

    def open_round(self, round_idx, clients, params, trainable, hook_state) -> PlainRound:
        return PlainRound()

    def stops_before(self, rounds_done: int) -> bool:
        return False


def stage_call(executor: Any, timeout_s: float | None) -> StageCall:
    """A :data:`StageCall` over ``executor`` (``client_call`` of :data:`PROTOCOL_STEP`)."""
    def call(requests: Mapping[str, ProtocolRequest]) -> dict[str, Any]:
        got = executor.client_call(list(requests), PROTOCOL_STEP, {c: (r,) for c, r in requests.items()}, timeout_s)
        return {c: got[c] if c in got else ClientFailure.missing(c) for c in requests}
    return call
