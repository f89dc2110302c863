"""``qsgd``: QSGD's stochastic quantisation to ``s`` levels of the norm (Alistarh, Grubic, Li, Tomioka and
Vojnovic, "QSGD: Communication-efficient SGD via gradient quantization and encoding", NeurIPS 2017).

Each coordinate is sent as its sign and a level ``l in {0, ..., s}`` with ``|x_i| / ||x|| * s`` rounded
stochastically (:mod:`.rounding`); it decodes to ``sign * ||x|| * l / s``. Unbiased, ``|error| < ||x|| / s``
per coordinate and, the paper's Lemma 3.1, ``E||Q(x) - x||^2 <= min(d / s^2, sqrt(d) / s) ||x||^2`` for a
bucket of ``d`` coordinates. ``qsgd:16`` (the default ``s``) takes the norm over the whole tensor; ``qsgd:16:512``
over buckets of 512 coordinates, the paper's experimental setting, which bounds ``d`` and so the variance on
large tensors at 4 bytes a bucket. Sent: the float32 norm(s), the packed sign bits, the levels in uint8 (uint16
when ``s > 255``): a fixed size per shape, instead of the paper's variable-length Elias coding, so the byte count
is known before training.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fedrsu.fl.compression.arguments import spec_error, whole_number
from fedrsu.fl.compression.codec import Encoded, finite_float32, size_of
from fedrsu.fl.compression.rounding import stochastic_round

NORM, SIGNS, LEVELS = "norm", "signs", "levels"
DEFAULT_LEVELS, MAX_LEVELS = 16, 65535


@dataclass(frozen=True)
class Qsgd:
    """``levels`` (s) quantisation levels of the norm; ``bucket`` coordinates share one norm (None: the tensor)."""

    levels: int = DEFAULT_LEVELS
    bucket: int | None = None

    @property
    def name(self) -> str:
        return f"qsgd:{self.levels}" + (f":{self.bucket}" if self.bucket else "")

    @property
    def level_dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self.levels <= 255 else np.uint16)

    def buckets(self, size: int) -> int:
        """How many norms a tensor of ``size`` coordinates sends."""
        return 1 if not self.bucket else math.ceil(size / self.bucket)

    def _as_buckets(self, flat: np.ndarray) -> np.ndarray:
        n = self.buckets(flat.size)
        width = self.bucket if self.bucket else flat.size
        if n * width == flat.size:
            return flat.reshape(n, width)
        padded = np.zeros(n * width, flat.dtype)  # the last bucket's tail: zeros (no norm, level 0)
        padded[: flat.size] = flat
        return padded.reshape(n, width)

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = finite_float32(x, self.name)
        flat = x.reshape(-1)
        rows = self._as_buckets(flat)
        norm = np.sqrt(np.einsum("ij,ij->i", rows, rows, dtype=np.float64)).astype(np.float32)
        safe = np.where(norm > 0, norm, np.float32(1))[:, None]
        r = np.abs(rows) * (np.float32(self.levels) / safe)
        level = np.clip(stochastic_round(r, rng), 0, self.levels).astype(self.level_dtype).reshape(-1)[:flat.size]
        return Encoded(self.name, tuple(x.shape), "float32",
                       {NORM: norm, SIGNS: np.packbits(np.signbit(flat)), LEVELS: level})

    def decode(self, enc: Encoded) -> np.ndarray:
        size = size_of(enc.shape)
        norm = np.asarray(enc.parts[NORM], dtype=np.float32)
        level = self._as_buckets(np.asarray(enc.parts[LEVELS]).astype(np.float32))
        magnitude = (level * (norm[:, None] / np.float32(self.levels))).reshape(-1)[:size]
        negative = np.unpackbits(np.asarray(enc.parts[SIGNS]), count=size).astype(bool)
        return np.where(negative, -magnitude, magnitude).reshape(enc.shape)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        size = size_of(shape)
        return 4 * self.buckets(size) + math.ceil(size / 8) + size * self.level_dtype.itemsize

    def values_shape(self, shape: tuple[int, ...]) -> None:
        return None


def qsgd_from_spec(arg: str | None, option: str) -> Qsgd:
    if arg is None:
        return Qsgd()
    levels, _, bucket = arg.partition(":")
    s = whole_number(levels, option, "qsgd levels", 1, MAX_LEVELS)
    if not bucket:
        if arg.endswith(":"):
            raise spec_error(option, "qsgd bucket must be a whole number >= 1 (qsgd:16:512)", arg)
        return Qsgd(s)
    return Qsgd(s, whole_number(bucket, option, "qsgd bucket", 1, 2**31 - 1))
