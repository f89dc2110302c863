"""``fl.compression`` as a transport: which runs compress (:func:`check_compression`), the client's encoder
(:class:`UploadEncoder`) and the server's side (:class:`CompressingExecutor`).

Compression is a property of the link, not of the round: the server's side wraps the run's executor (the
transport between the server and its clients, in process or on Ray), so the round loop, the round protocols
(``fl.privacy``) and every algorithm see plain float32 :class:`~fedrsu.fl.wire.ClientUpdate` objects. The
wrapper encodes the round's download (``fl.compression.download``), hands the clients the encoded
:class:`~fedrsu.fl.compression.params.CompressedParams` (what Ray puts and moves), takes back their encoded
uploads and decodes them (``sent + decoded delta``, the delta being from what the client decoded) before
anything aggregates them, keeping each update's encoded size as its ``wire_nbytes``. As a :class:`~fedrsu.fl.wire.WireSizes` it gives the round loop
the encoded sizes before training (``Chain.nbytes_for``: the straggler plan's upload and download times) and
the round's ``comm/compression_ratio`` and ``comm/error_norm``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.common.configtools import ConfigError
from fedrsu.common.seeding import stable_seed
from fedrsu.config.compression import CompressionConfig
from fedrsu.fl.compression.codec import Chain
from fedrsu.fl.compression.params import RESIDUAL_KEY, CompressedParams, compressible, decode_any, encode_params
from fedrsu.fl.compression.registry import parse_chain
from fedrsu.fl.wire import ClientFailure, ClientUpdate, Distribution


@dataclass(frozen=True)
class Codecs:
    """A run's chains: ``upload`` (each client's update), ``download`` (the broadcast), and error feedback."""

    upload: Chain
    download: Chain
    error_feedback: bool = False


def _chain(spec: str, option: str) -> Chain:
    try:
        return parse_chain(spec, option)
    except ValueError as exc:
        raise ConfigError(option, str(exc).removeprefix(f"{option}: ")) from exc


def check_compression(cfg: CompressionConfig, algorithm: Any) -> Codecs | None:
    """The run's :class:`Codecs`, or None when nothing is compressed: ``fl.compression`` is off, or the
    algorithm sends nothing over a link (Central's one pooled client holds the data where the server is;
    Local uploads nothing and sends each client its starting weights once, as they are). A spec the codec
    registry does not read raises :class:`ConfigError` naming ``fl.compression.upload`` / ``.download``."""
    upload, download = _chain(cfg.upload, "fl.compression.upload"), _chain(cfg.download, "fl.compression.download")
    if not cfg.enabled or algorithm.pooled_data or algorithm.upload != "global":
        return None
    return Codecs(upload, download, cfg.error_feedback)


def _rng(*parts: object) -> np.random.Generator:
    return np.random.default_rng(stable_seed("compression", *parts))


def _nbytes_for(chain: Chain, params: Mapping[str, np.ndarray] | None) -> int:
    if params is None:
        return 0
    return int(sum(chain.nbytes_for(tuple(np.shape(v))) if compressible(v) else np.asarray(v).nbytes
                   for v in params.values()))


class UploadEncoder:
    """The client's side: its upload (and side uploads) encoded, its error-feedback residual in ``state``."""

    def __init__(self, codecs: Codecs, seed: int, client_id: str):
        self.codecs, self.seed, self.client_id = codecs, seed, client_id

    def received(self, params: Any) -> P.Params | None:
        """The weights a fit received (a compressed download decoded)."""
        return decode_any(params, self.codecs.download)

    def encode(self, round_idx: int, received: Mapping[str, np.ndarray], upload: P.Params,
               extras: Mapping[str, P.Params], state: dict[str, Any]) -> tuple[CompressedParams, dict[str, Any]]:
        """``upload`` as its delta from ``received`` through the upload chain (with the residual under error
        feedback, updated in ``state``); each side upload's tensors encoded as values. Seeded by (run seed,
        round, client)."""
        codecs = self.codecs
        rng = _rng("upload", self.seed, round_idx, self.client_id)
        residual = state.get(RESIDUAL_KEY, {}) if codecs.error_feedback else None
        sent, new_residual = encode_params(upload, codecs.upload, rng, base=received, residual=residual)
        if codecs.error_feedback:
            state[RESIDUAL_KEY] = {**(residual or {}), **new_residual}
        side = {name: encode_params(v, codecs.upload, rng)[0] for name, v in extras.items()}
        return sent, side


class CompressingExecutor:
    """A :class:`~fedrsu.fl.execution.ClientExecutor` whose fits cross compressed (the module doc); every
    other call goes to the executor it wraps."""

    def __init__(self, inner: Any, codecs: Codecs, seed: int):
        self._inner, self.codecs, self.seed = inner, codecs, seed
        self._sent: dict[int, Mapping[str, np.ndarray] | None] = {}  # submit_fit key -> the weights sent to its client
        self._arrived: dict[str, tuple[int, int, float]] = {}  # client -> (float32 bytes, encoded bytes, error norm)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    # ------------------------------------------------------------------ down
    def _down(self, round_idx: int, dist: Distribution) -> Distribution:
        """The distribution as sent (its weights encoded with the download chain; the extras as they are)."""
        chain = self.codecs.download
        if not chain.codecs:
            return dist

        def encoded(params: P.Params | None, who: str) -> Any:
            return None if params is None else encode_params(params, chain, _rng("download", self.seed, round_idx, who))[0]

        return Distribution(encoded(dist.shared, "shared"), {c: encoded(p, c) for c, p in dist.per_client.items()},
                            dist.extras)

    # ------------------------------------------------------------------ up
    def _arrive(self, got: ClientUpdate | ClientFailure, base: Mapping[str, np.ndarray] | None):
        """A client's result with its upload decoded onto ``base``, the server's own weights it sent (a compressed
        download's client trained from their decoded copy and sent its change from it: the server's model stays
        float32), its encoded size kept as ``wire_nbytes``."""
        if not isinstance(got, ClientUpdate) or not isinstance(got.params, CompressedParams):
            return got
        chain, sent = self.codecs.upload, got.params
        extras = {k: decode_any(v, chain) for k, v in got.extras.items()}
        raw = sent.float32_nbytes + sum(v.float32_nbytes if isinstance(v, CompressedParams) else P.nbytes(v)
                                        for v in got.extras.values())
        wire = got.nbytes
        self._arrived[got.client_id] = (raw, wire, sent.error_norm)
        return replace(got, params=decode_any(sent, chain, base), extras=extras, wire_nbytes=wire)

    def fit(self, round_idx: int, client_ids: list[str], distribution: Distribution, max_steps):
        results = self._inner.fit(round_idx, client_ids, self._down(round_idx, distribution), max_steps)
        return {c: self._arrive(r, distribution.params_for(c)) for c, r in results.items()}

    def submit_fit(self, key: int, client_id: str, round_idx: int, distribution: Distribution, max_steps) -> None:
        self._sent[key] = distribution.params_for(client_id)
        self._inner.submit_fit(key, client_id, round_idx, self._down(round_idx, distribution), max_steps)

    def fit_result(self, key: int):
        return self._arrive(self._inner.fit_result(key), self._sent.pop(key, None))

    # ------------------------------------------------------------------ WireSizes
    def down_nbytes(self, params: P.Params | None) -> int:
        return _nbytes_for(self.codecs.download, params)

    def up_nbytes(self, params: P.Params | None) -> int:
        return _nbytes_for(self.codecs.upload, params)

    def round_metrics(self, updates: list[ClientUpdate]) -> dict[str, float]:
        """``comm/compression_ratio`` (float32 bytes / encoded bytes of the updates) and ``comm/error_norm``
        (the mean over them of what encoding lost, L2) of the round's arrived updates."""
        stats = [self._arrived.pop(u.client_id) for u in updates if u.client_id in self._arrived]
        self._arrived.clear()
        if not stats:
            return {}
        raw, wire = sum(s[0] for s in stats), sum(s[1] for s in stats)
        return {S.COMM_COMPRESSION_RATIO: raw / wire if wire else float("nan"),
                S.COMM_ERROR_NORM: float(np.mean([s[2] for s in stats]))}
