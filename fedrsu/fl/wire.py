"""The wire types: what crosses between the server and a client, in either direction.

Down: a :class:`Distribution` (the round's shared weights, per-client weights, small
extras). Up: a :class:`ClientUpdate` (weights and numbers, never points), a
:class:`ClientFailure` with its reason, or an :class:`EvalResult` of metric sums.
Weights are ``dict[str, numpy.ndarray]`` (:mod:`fedrsu.common.params`), so they pass through
Ray's object store without copies; nothing here knows the task a client trains on.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Mapping, Protocol

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.metric_sums import MetricSums


@dataclass(frozen=True)
class Distribution:
    """What goes down: weights shared by all (one ``ray.put``) and/or per-client weights."""

    shared: P.Params | None
    per_client: Mapping[str, P.Params] = field(default_factory=dict)
    extras: Mapping[str, P.Params] = field(default_factory=dict)  # shared, small

    def params_for(self, client_id: str) -> P.Params:
        return self.per_client.get(client_id, self.shared)  # type: ignore[return-value]


@dataclass
class ClientUpdate:
    """What a client uploads after local training: weights and numbers, never points.

    ``loss_parts`` holds the mean of each named term of the task's loss over the round
    (for scene flow ``chamfer`` and ``smoothness``; a quadratic task has none).
    """

    client_id: str
    params: P.Params | None
    num_samples: int  # size of the local training set (FedAvg weight N_k)
    steps: int  # optimizer steps taken this round, all phases (FedNova's tau_k)
    loss: float
    loss_parts: dict[str, float] = field(default_factory=dict)
    extras: dict[str, P.Params] = field(default_factory=dict)
    train_time_s: float = 0.0
    wire_nbytes: int | None = None  # the bytes it crossed as, once the transport decoded it (fl.compression)

    @property
    def nbytes(self) -> int:
        """The bytes of its upload as it crossed: encoded when compressed (a ``CompressedParams`` counts its
        encoded arrays), the weights' otherwise."""
        if self.wire_nbytes is not None:
            return self.wire_nbytes
        return P.nbytes(self.params) + sum(P.nbytes(v) for v in self.extras.values())


class WireSizes(Protocol):
    """What a payload costs on the wire, before it is sent (the straggler plan's sizes), and the round's
    transport metrics; :class:`PlainWire` is float32 as it is, ``fl.compression``'s transport the encoded size."""

    def down_nbytes(self, params: P.Params | None) -> int: ...

    def up_nbytes(self, params: P.Params | None) -> int:
        """The bytes of an upload of weights shaped like ``params``."""
        ...

    def round_metrics(self, updates: list["ClientUpdate"]) -> dict[str, float]: ...


class PlainWire:
    """Weights cross as they are."""

    def down_nbytes(self, params: P.Params | None) -> int:
        return P.nbytes(params)

    def up_nbytes(self, params: P.Params | None) -> int:
        return P.nbytes(params)

    def round_metrics(self, updates: list["ClientUpdate"]) -> dict[str, float]:
        return {}


class FailureCause(str, Enum):
    """Why a client asked to work gave nothing back; set where the failure happens (the executor), never
    read back from the reason's text. The values are the ``cause`` column of the dropped-clients table."""

    ERROR = S.CAUSE_ERROR  # the client's own code raised, or its actor's constructor did: a retry repeats it
    FAULT = S.CAUSE_FAULT  # the runtime failed it: the actor died or restarted, the call was cancelled, nothing came back
    LATE = S.CAUSE_LATE  # it missed the real round deadline (runtime.round_timeout_s) and was cancelled: listed, not counted


@dataclass
class ClientFailure:
    """A client that gave no result: its ``reason`` in words (for people) and its ``cause`` (for code)."""

    client_id: str
    reason: str
    cause: FailureCause = FailureCause.ERROR

    @property
    def deterministic(self) -> bool:
        """A retry would fail the same way (the client's own code raised)."""
        return self.cause is FailureCause.ERROR

    @classmethod
    def missing(cls, client_id: str) -> "ClientFailure":
        """A client that was asked and gave no result at all (nothing came back: a runtime fault)."""
        return cls(client_id, "no result", FailureCause.FAULT)


@dataclass
class EvalResult:
    client_id: str
    sums: MetricSums
    zero_flow: MetricSums | None = None  # the same test points scored for a zero-flow prediction
