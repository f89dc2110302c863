"""A whole update through a codec chain: what a client sends instead of its weights, and back.

:func:`encode_params` turns weights into a :class:`CompressedParams`: each float tensor of more than one
value is encoded with the :class:`~fedrsu.fl.compression.codec.Chain`; a tensor with a ``base`` (the weights
the client received) is sent as its change from it (the delta, the thing worth compressing), one without
(a DP vector, SCAFFOLD's control-variate change) as its value; non-float entries (BatchNorm's
``num_batches_tracked``) and scalars go as they are. :func:`decode_params` rebuilds ``base + decoded delta``
on the server. With a ``residual`` (error feedback, Stich et al. 2018; Karimireddy et al. 2019) the residual
is added before encoding and the new residual is what the encoding lost: ``(delta + residual) -
decode(encode(delta + residual))``; it is the client's state (``FLClient.state``), so it is checkpointed,
parked and restored with the client.

A :class:`CompressedParams` is a read-only mapping of key to :class:`~fedrsu.fl.compression.codec.Encoded`
(or the raw array), so ``fedrsu.common.params.nbytes`` of it is its encoded size, and what Ray moves for it
is the encoded arrays.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from fedrsu.common import params as P
from fedrsu.fl.compression.codec import Chain, Encoded

RESIDUAL_KEY = "compression/residual"  # FLClient.state: the error-feedback residual, per uploaded key


@dataclass(frozen=True)
class CompressedParams(Mapping):
    """Weights as they cross the wire: ``entries`` key -> :class:`Encoded` (a compressed float tensor) or the
    array as it is; the keys in ``relative`` are changes from the receiver's base weights. ``error_norm``: the
    L2 norm of what encoding lost over every entry (with error feedback: the new residual's), metadata for the
    logs (not counted in :attr:`nbytes`)."""

    chain: str
    entries: Mapping[str, Encoded | np.ndarray]
    relative: frozenset[str] = frozenset()
    error_norm: float = 0.0

    def __getitem__(self, key: str) -> Encoded | np.ndarray:
        return self.entries[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def nbytes(self) -> int:
        """The bytes of the arrays that cross (encoded parts, raw entries)."""
        return int(sum(v.nbytes for v in self.entries.values()))

    @property
    def float32_nbytes(self) -> int:
        """The bytes the same entries take uncompressed (float32 for every encoded tensor)."""
        return int(sum(4 * int(np.prod(v.shape, dtype=np.int64)) if isinstance(v, Encoded) else v.nbytes
                       for v in self.entries.values()))


def compressible(value: np.ndarray) -> bool:
    """A float tensor of more than one value (scalars and counters go as they are)."""
    return P.is_float(value) and np.asarray(value).size > 1


def encode_params(params: Mapping[str, np.ndarray], chain: Chain, rng: np.random.Generator,
                  base: Mapping[str, np.ndarray] | None = None,
                  residual: Mapping[str, np.ndarray] | None = None) -> tuple[CompressedParams, dict[str, np.ndarray]]:
    """``params`` through ``chain`` (the module doc); returns it and the new residual (empty without one)."""
    entries: dict[str, Encoded | np.ndarray] = {}
    relative, lost, new_residual = set(), 0.0, {}
    base = base or {}
    for k, v in params.items():
        v = np.asarray(v)
        if not compressible(v):
            entries[k] = v
            continue
        x = v.astype(np.float32)
        if k in base and np.shape(base[k]) == v.shape:
            x = x - np.asarray(base[k], dtype=np.float32)
            relative.add(k)
        if residual is not None and k in residual:
            x = x + residual[k]
        enc = chain.encode(x, rng)
        err = x - chain.decode(enc)
        lost += float(np.sum(np.square(err, dtype=np.float64)))
        if residual is not None:
            new_residual[k] = err.astype(np.float32)
        entries[k] = enc
    return CompressedParams(chain.name, entries, frozenset(relative), float(np.sqrt(lost))), new_residual


def decode_params(sent: CompressedParams, chain: Chain, base: Mapping[str, np.ndarray] | None = None) -> P.Params:
    """The weights ``sent`` stands for: ``base + decoded`` for its relative entries, the decoded value otherwise."""
    out: P.Params = {}
    for k, v in sent.entries.items():
        if not isinstance(v, Encoded):
            out[k] = np.asarray(v)
            continue
        x = chain.decode(v)
        if k in sent.relative:
            if base is None or k not in base:
                raise ValueError(f"fl.compression: '{k}' was sent as a change from weights the server has no copy of")
            ref = np.asarray(base[k])
            out[k] = (ref.astype(np.float32) + x).astype(ref.dtype)
        else:
            out[k] = x.astype(np.dtype(v.dtype)) if np.dtype(v.dtype).kind == "f" else x
    return out


def decode_any(value, chain: Chain, base: Mapping[str, np.ndarray] | None = None):
    """``value`` decoded when it is a :class:`CompressedParams`, as it is otherwise (None, plain weights)."""
    return decode_params(value, chain, base) if isinstance(value, CompressedParams) else value
