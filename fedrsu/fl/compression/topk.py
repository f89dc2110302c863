"""``topk``: keep the largest-magnitude coordinates of each tensor, send their positions and float32 values.

``topk:0.1`` keeps a fraction of each tensor (``round(0.1 * size)``, at least one), ``topk:1000`` a count (clipped
to the tensor's size); an integer spelling is a count, a decimal one a fraction (``topk:1.0`` keeps all). The
positions travel as whichever is smaller for the tensor's shape: a packed bitmap (``size / 8`` bytes) or the
sorted indices in the smallest unsigned dtype that holds them (uint8/16/32/64); the kept ``values`` are float32,
so a later codec of the chain can quantise them (``topk:0.1+int8``). The byte count depends on the shape only.

Top-k is biased but a contraction: ``||x - topk(x)||^2 <= (1 - k/d) ||x||^2`` (Stich, Cordonnier and Jaggi,
"Sparsified SGD with memory", NeurIPS 2018); every dropped coordinate is no larger than the smallest kept one.
Its convergence relies on error feedback, the client adding back what it did not send (Stich et al. 2018;
Karimireddy et al., "Error feedback fixes SignSGD and other gradient compression schemes", ICML 2019): client
state around the codec, not the codec's (a codec has no memory between rounds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fedrsu.fl.compression.arguments import spec_error
from fedrsu.fl.compression.codec import VALUES, Encoded, finite_float32, size_of

BITMAP, INDICES = "bitmap", "indices"


@dataclass(frozen=True)
class TopK:
    """Keep ``fraction`` of each tensor's coordinates, or ``count`` of them (exactly one of the two is set)."""

    fraction: float | None = None
    count: int | None = None

    @property
    def name(self) -> str:
        return f"topk:{self.fraction!r}" if self.fraction is not None else f"topk:{self.count}"

    def kept(self, size: int) -> int:
        """How many coordinates a tensor of ``size`` keeps."""
        if self.count is not None:
            return min(self.count, size)
        return min(size, max(1, round(self.fraction * size))) if size else 0

    def _uses_bitmap(self, size: int) -> bool:
        return math.ceil(size / 8) < self.kept(size) * _index_dtype(size).itemsize

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = finite_float32(x, self.name)
        flat, size = x.reshape(-1), x.size
        mask = _largest(np.abs(flat), self.kept(size))
        if self._uses_bitmap(size):
            positions = {BITMAP: np.packbits(mask)}
        else:
            positions = {INDICES: np.flatnonzero(mask).astype(_index_dtype(size))}
        return Encoded(self.name, tuple(x.shape), "float32", {**positions, VALUES: flat[mask]})

    def decode(self, enc: Encoded) -> np.ndarray:
        size = size_of(enc.shape)
        if BITMAP in enc.parts:
            where = np.unpackbits(np.asarray(enc.parts[BITMAP]), count=size).view(bool)
        else:
            where = np.asarray(enc.parts[INDICES]).astype(np.intp)
        out = np.zeros(size, np.float32)
        out[where] = np.asarray(enc.parts[VALUES], dtype=np.float32)
        return out.reshape(enc.shape)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        size = size_of(shape)
        k = self.kept(size)
        positions = math.ceil(size / 8) if self._uses_bitmap(size) else k * _index_dtype(size).itemsize
        return positions + 4 * k

    def values_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        return (self.kept(size_of(shape)),)


def _largest(magnitude: np.ndarray, k: int) -> np.ndarray:
    """The mask of ``k`` largest entries of ``magnitude``: above the k-th largest value (a linear-time partition);
    ties at that value, when there are more than fit, resolved by ``argpartition``."""
    size = magnitude.size
    if k >= size:
        return np.ones(size, bool)
    if k == 0:
        return np.zeros(size, bool)
    mask = magnitude >= np.partition(magnitude, size - k)[size - k]
    if np.count_nonzero(mask) != k:
        mask = np.zeros(size, bool)
        mask[np.argpartition(magnitude, size - k)[size - k:]] = True
    return mask


def _index_dtype(size: int) -> np.dtype:
    """The smallest unsigned dtype that holds every index of a tensor of ``size`` coordinates."""
    return np.min_scalar_type(max(size - 1, 0))


def topk_from_spec(arg: str | None, option: str) -> TopK:
    message = "topk fraction must be in (0, 1] or a count >= 1 (topk:0.1, topk:1000)"
    if arg is None:
        raise ValueError(f"{option}: codec 'topk' needs a fraction or a count, e.g. 'topk:0.1' or 'topk:1000'")
    try:
        count = int(arg)
    except ValueError:
        count = None
    if count is not None:
        if count < 1:
            raise spec_error(option, message, arg)
        return TopK(count=count)
    try:
        fraction = float(arg)
    except ValueError:
        raise spec_error(option, message, arg) from None
    if not 0 < fraction <= 1:  # also refuses nan
        raise spec_error(option, message, arg)
    return TopK(fraction=fraction)
