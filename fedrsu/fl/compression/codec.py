"""The codec contract of ``fl.compression``: one tensor in, the arrays that really cross the wire out.

A :class:`Codec` is a small frozen value with ``encode(x, rng) -> Encoded`` and ``decode(Encoded) -> x'``.
An :class:`Encoded` holds only compact numpy arrays (int8 values, packed sign bits, int32 indices, one
float32 scale, ...) and nested :class:`Encoded` parts, so what Ray moves for it *is* the compressed
payload; :attr:`Encoded.nbytes` is the exact count of the bytes those arrays hold (the logged
``comm/bytes_up``, the simulated clock's upload size). A :class:`Chain` composes codecs: each later codec
encodes the ``values`` part of the one before (``topk`` then ``int8``: the indices stay int32, the kept
values become int8 with a scale). Error feedback is not a codec: it is client state kept around one
(:mod:`fedrsu.fl.compression` integration), because a codec has no memory between rounds.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Protocol, Union

import numpy as np

Part = Union[np.ndarray, "Encoded"]
VALUES = "values"  # the part a later codec of a chain encodes


def finite_float32(x: np.ndarray, codec: str) -> np.ndarray:
    """``x`` as a float32 array of its own shape (a scalar stays shape ``()``); a ``ValueError`` naming ``codec``
    when it holds NaN or inf (or a float64 beyond float32's range): no codec can send those faithfully."""
    x = np.asarray(x)
    if x.dtype != np.float32:
        with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf, refused below
            x = x.astype(np.float32)
    if x.size and not np.isfinite(x).all():
        bad = int(x.size - np.count_nonzero(np.isfinite(x)))
        raise ValueError(f"fl.compression: codec '{codec}' got {bad} non-finite value(s) (NaN or inf) in a tensor of "
                         f"shape {tuple(x.shape)}; a diverged update cannot be compressed")
    return x


def size_of(shape: tuple[int, ...]) -> int:
    """The number of coordinates of ``shape`` (1 for a scalar's ``()``)."""
    return int(np.prod(shape, dtype=np.int64))


@dataclass(frozen=True)
class Encoded:
    """One tensor as it crosses the wire: the codec that made it, the original shape and dtype, its parts."""

    codec: str
    shape: tuple[int, ...]
    dtype: str
    parts: Mapping[str, Part]

    @property
    def nbytes(self) -> int:
        """The bytes of every array in it (nested parts included); names, shape and dtype are not counted."""
        return sum(p.nbytes for p in self.parts.values())


class Codec(Protocol):
    """One step of a chain; ``name`` is its config spelling (``bf16``, ``int8``, ``topk``, ...)."""

    name: str

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        """``x`` (any float array) as compact arrays; ``rng`` drives stochastic rounding (seeded by the caller)."""
        ...

    def decode(self, enc: Encoded) -> np.ndarray:
        """The float32 array of ``enc.shape`` that ``enc`` stands for."""
        ...

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        """``encode(x).nbytes`` for every ``x`` of ``shape``, known before training (the straggler plan's upload size)."""
        ...

    def values_shape(self, shape: tuple[int, ...]) -> tuple[int, ...] | None:
        """The shape of the float32 ``values`` part a later codec of a chain encodes; None: it leaves none."""
        ...


@dataclass(frozen=True)
class Chain:
    """Codecs applied in order; the empty chain sends float32 as it is."""

    codecs: tuple[Codec, ...] = ()

    @property
    def name(self) -> str:
        return "+".join(c.name for c in self.codecs) or "none"

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = np.asarray(x)
        if not self.codecs:
            return Encoded("none", tuple(x.shape), str(x.dtype), {VALUES: np.ascontiguousarray(x, dtype=np.float32)})
        enc = self.codecs[0].encode(x, rng)
        return _encode_values(enc, self.codecs[1:], rng)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        if not self.codecs:
            return 4 * int(np.prod(shape, dtype=np.int64))
        total, shape_ = 0, tuple(shape)
        for i, codec in enumerate(self.codecs):
            values = codec.values_shape(shape_)
            last = i == len(self.codecs) - 1
            own = codec.nbytes_for(shape_)
            if last:
                return total + own
            if values is None:
                raise ValueError(f"fl.compression: codec '{codec.name}' leaves no float32 values for "
                                 f"'{self.codecs[i + 1].name}' to encode")
            total += own - 4 * int(np.prod(values, dtype=np.int64))  # its values are re-encoded by the next codec
            shape_ = values
        return total

    def decode(self, enc: Encoded) -> np.ndarray:
        if not self.codecs:
            return np.asarray(enc.parts[VALUES], dtype=np.float32).reshape(enc.shape)
        return _decode_values(enc, self.codecs)


def _encode_values(enc: Encoded, rest: tuple[Codec, ...], rng: np.random.Generator) -> Encoded:
    if not rest:
        return enc
    values = enc.parts.get(VALUES)
    if not isinstance(values, np.ndarray) or values.dtype != np.float32:
        raise ValueError(f"fl.compression: codec '{enc.codec}' leaves no float32 values for '{rest[0].name}' to encode")
    inner = _encode_values(rest[0].encode(enc.parts[VALUES], rng), rest[1:], rng)
    return Encoded(enc.codec, enc.shape, enc.dtype, {**enc.parts, VALUES: inner})


def _decode_values(enc: Encoded, codecs: tuple[Codec, ...]) -> np.ndarray:
    head, rest = codecs[0], codecs[1:]
    if rest:
        values = _decode_values(enc.parts[VALUES], rest)  # type: ignore[arg-type]
        enc = Encoded(enc.codec, enc.shape, enc.dtype, {**enc.parts, VALUES: values})
    return head.decode(enc)
