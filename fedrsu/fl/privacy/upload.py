"""The client's side of ``fl.privacy``: what a client uploads instead of its weights.

Each round the server announces an :class:`UploadSpec` (stage ``begin``); after local training
:meth:`ClientSession.upload` turns (received weights, trained weights) into one vector

    [ w * Delta, w, (b) ],   Delta = trained - received over the spec's keys,

clipped to the DP norm C (``b = 1[||Delta|| <= C]`` for adaptive clipping), noised for local DP,
with ``w`` the client's FedAvg weight (its sample count; 1 under DP, whose sensitivity needs equal
weights), and, under secure aggregation, quantised and masked (:mod:`fedrsu.fl.privacy.secagg`).
The stages of the protocol are typed requests (:class:`BeginRequest`, :class:`ShareRequest`,
:class:`ReceiveRequest`, :class:`UnmaskRequest`) that a client runs on itself
(``FLClient.protocol_step``, the round-protocol seam of :mod:`fedrsu.fl.protocol`), so keys and seeds
stay where the client lives.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from fedrsu.common import params as P
from fedrsu.fl.privacy.clipping import group_clip, l2_clip
from fedrsu.fl.privacy.quantize import quantize
from fedrsu.fl.privacy.secagg import RoundSetup, SecAggClient, SecAggError
from fedrsu.common.seeding import stable_seed

VECTOR_KEY = "privacy/update"  # a private update in the clear (DP without secure aggregation)
MASKED_KEY = "privacy/masked"  # a masked fixed-point update (secure aggregation)


@dataclass(frozen=True)
class UploadSpec:
    """What the server tells every client of a round before it trains."""

    round: int
    keys: tuple[str, ...]  # the update's entries, in vector order (weights the server distributed)
    weighted: bool  # True: w = the client's sample count; False: w = 1 (DP)
    clip_norm: float | None = None  # DP: the L2 clip of Delta (of its parameters when buffers have their own)
    buffer_clip_norm: float | None = None  # DP: the L2 clip of the buffers' part (None: clipped with the rest)
    buffer_keys: frozenset[str] = frozenset()  # the keys that are buffers (BatchNorm statistics), not parameters
    indicator: bool = False  # adaptive clipping: append b = 1[||Delta|| <= C]
    local_noise_multiplier: float = 0.0  # local DP: noise of std z * (the coordinate's clip norm) on Delta
    noise_seed: int | None = None  # None: noise from the OS (private); else reproducible (NOT private)
    secagg_bits: int | None = None  # None: no secure aggregation
    bounds: tuple[float, ...] = ()  # secure aggregation: |Delta| of each key's coordinates is clamped to its bound

    @property
    def extra(self) -> int:
        """Coordinates after Delta: the weight, and the indicator."""
        return 1 + int(self.indicator)


@dataclass(frozen=True)
class BeginReply:
    weight: float
    advert: Any = None  # secagg.Advert when secure aggregation is on


def coordinate_scales(scales: np.ndarray, sizes: list[int]) -> np.ndarray:
    """Per-key scales (then the weight's, the indicator's) expanded to one per vector coordinate."""
    s, k = np.asarray(scales, dtype=np.float64), len(sizes)
    return np.concatenate([np.repeat(s[:k], sizes), s[k:]])


def buffer_mask(spec: UploadSpec, params: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per coordinate of Delta: True where it belongs to a buffer."""
    return np.repeat([k in spec.buffer_keys for k in spec.keys], [np.asarray(params[k]).size for k in spec.keys])


def clip_norms(spec: UploadSpec, params: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per coordinate of Delta: the clip norm of its group (the sensitivity unit of its noise)."""
    if spec.buffer_clip_norm is None:
        return np.full(sum(np.asarray(params[k]).size for k in spec.keys), float(spec.clip_norm))
    return np.where(buffer_mask(spec, params), spec.buffer_clip_norm, spec.clip_norm)


def noise_stds(spec: UploadSpec, params: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per coordinate of Delta: the std of local DP's noise."""
    return spec.local_noise_multiplier * clip_norms(spec, params)


def update_vector(spec: UploadSpec, received: Mapping[str, np.ndarray], trained: Mapping[str, np.ndarray]) -> np.ndarray:
    """Delta over ``spec.keys`` as one float64 vector (a key the client keeps, e.g. a personal head, is 0)."""
    parts = []
    for k in spec.keys:
        base = np.asarray(received[k], dtype=np.float64)
        parts.append((np.asarray(trained[k], dtype=np.float64) - base).ravel() if k in trained else np.zeros(base.size))
    return np.concatenate(parts) if parts else np.zeros(0)


class ClientSession:
    """One client's privacy state for one round (kept in the client's process, never checkpointed)."""

    def __init__(self, spec: UploadSpec, client_id: str, num_samples: int):
        self.spec, self.client_id = spec, client_id
        self.weight = float(num_samples) if spec.weighted else 1.0
        self.secagg = None if spec.secagg_bits is None else SecAggClient(client_id, spec.round, spec.secagg_bits)
        self.scales: np.ndarray | None = None  # per key (then the weight, the indicator): the fixed-point scale

    def _rng(self) -> np.random.Generator:
        if self.spec.noise_seed is None:
            return np.random.default_rng()
        return np.random.default_rng(stable_seed("privacy-local-noise", self.spec.noise_seed, self.client_id))

    def transform_upload(self, round_idx: int, received: Mapping[str, np.ndarray], trained: Mapping[str, np.ndarray],
                         extras: Mapping[str, Any]) -> P.Params:
        """The private upload of this round's training (replaces the weights)."""
        spec = self.spec
        if round_idx != spec.round:
            raise SecAggError(f"client '{self.client_id}': privacy session of round {spec.round} used in round {round_idx}")
        if extras:
            raise ValueError(f"client '{self.client_id}': side uploads {sorted(extras)} would leave the client in the "
                             "clear under fl.privacy")
        delta = update_vector(spec, received, trained)
        tail = [self.weight]
        if spec.clip_norm is not None:
            if spec.buffer_clip_norm is None:
                delta, norm = l2_clip(delta, spec.clip_norm)
            else:
                delta, norm = group_clip(delta, buffer_mask(spec, received), (spec.clip_norm, spec.buffer_clip_norm))
            if spec.indicator:
                tail.append(float(norm <= spec.clip_norm))
        if spec.local_noise_multiplier > 0:
            delta = delta + self._rng().normal(0.0, 1.0, delta.size) * noise_stds(spec, received)
        if self.secagg is None:
            return {VECTOR_KEY: np.concatenate([self.weight * delta, tail]).astype(np.float32)}
        if self.scales is None:
            raise SecAggError(f"client '{self.client_id}': no quantisation scale (the share stage did not run)")
        sizes = [np.asarray(received[k]).size for k in spec.keys]
        bound = np.repeat(np.asarray(spec.bounds, dtype=np.float64), sizes)
        scale = coordinate_scales(self.scales, sizes)
        q = quantize(np.concatenate([self.weight * np.clip(delta, -bound, bound), tail]), scale, spec.secagg_bits)
        return {MASKED_KEY: self.secagg.mask(q)}


def _secagg_session(session: ClientSession | None, client_id: str, stage: str) -> ClientSession:
    if session is None or session.secagg is None:
        raise SecAggError(f"client '{client_id}': stage '{stage}' without a secure-aggregation session")
    return session


@dataclass(frozen=True)
class BeginRequest:
    """The round's announcement: a new session from its :class:`UploadSpec`; the reply is the weight (and
    secure aggregation's key advertisement)."""

    spec: UploadSpec
    stage: ClassVar[str] = "begin"

    def apply(self, session, client_id: str, num_samples: int) -> tuple[ClientSession, BeginReply]:
        session = ClientSession(self.spec, client_id, num_samples)
        return session, BeginReply(session.weight, None if session.secagg is None else session.secagg.advertise())


@dataclass(frozen=True)
class ShareRequest:
    """Secure aggregation: the round's roster and the fixed-point scales; the reply is the encrypted shares."""

    setup: RoundSetup
    scales: tuple[float, ...]
    stage: ClassVar[str] = "share"

    def apply(self, session, client_id: str, num_samples: int):
        session = _secagg_session(session, client_id, self.stage)
        if not isinstance(self.setup, RoundSetup) or len(self.scales) != len(session.spec.keys) + session.spec.extra:
            raise SecAggError(f"client '{client_id}': malformed share request")
        session.scales = np.asarray(self.scales, dtype=np.float64)
        return session, session.secagg.share(self.setup)


@dataclass(frozen=True)
class ReceiveRequest:
    """Secure aggregation: the shares addressed to this client and who is still in the round."""

    ciphertexts: Mapping[str, bytes]
    u2: tuple[str, ...]
    stage: ClassVar[str] = "receive"

    def apply(self, session, client_id: str, num_samples: int):
        session = _secagg_session(session, client_id, self.stage)
        session.secagg.receive(self.ciphertexts, self.u2)
        return session, None


@dataclass(frozen=True)
class UnmaskRequest:
    """Secure aggregation: who survived and who dropped; the reply is the shares that unmask the sum. The
    round's secrets go with the session."""

    survivors: tuple[str, ...]
    dropped: tuple[str, ...]
    stage: ClassVar[str] = "unmask"

    def apply(self, session, client_id: str, num_samples: int):
        session = _secagg_session(session, client_id, self.stage)
        return None, session.secagg.unmask(list(self.survivors), list(self.dropped))
