"""``int8``: symmetric 8-bit quantisation with stochastic rounding, one float32 scale per tensor or per channel.

``scale = max|x| / 127`` over the tensor (``int8``, ``int8:tensor``) or over each output channel, the first axis
of a tensor of two or more dimensions (``int8:channel``: a convolution's or linear layer's rows keep their own
range; a bias or scalar falls back to one scale). Each coordinate is ``x / scale`` rounded stochastically
(:mod:`.rounding`) to an integer in [-127, 127]: unbiased, ``E[decode(encode(x))] = x``, with
``|error| < scale`` and variance at most ``scale^2 / 4`` per coordinate. 1 byte a coordinate (4x smaller than
float32) plus 4 bytes a scale. The scheme is QSGD's with the max norm and 127 levels (Alistarh et al., NeurIPS
2017), the form of NVFlare's and FedML's 8-bit quantisers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedrsu.fl.compression.arguments import spec_error
from fedrsu.fl.compression.codec import VALUES, Encoded, finite_float32, size_of
from fedrsu.fl.compression.rounding import stochastic_round

LEVELS = 127
SCALE = "scale"
GRANULARITIES = ("tensor", "channel")


@dataclass(frozen=True)
class Int8:
    """Symmetric int8 with stochastic rounding; ``granularity`` ``tensor`` (one scale) or ``channel`` (per row)."""

    granularity: str = "tensor"

    @property
    def name(self) -> str:
        return "int8" if self.granularity == "tensor" else f"int8:{self.granularity}"

    def _rows(self, shape: tuple[int, ...]) -> int:
        """How many scales a tensor of ``shape`` gets."""
        return shape[0] if self.granularity == "channel" and len(shape) >= 2 else 1

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = finite_float32(x, self.name)
        rows = _as_rows(x, self._rows(x.shape))
        peak = np.max(np.abs(rows), axis=1) if rows.size else np.zeros(len(rows), np.float32)
        scale = (peak / np.float32(LEVELS)).astype(np.float32)
        safe = np.where(scale > 0, scale, np.float32(1))[:, None]  # an all-zero row sends zeros
        q = np.clip(stochastic_round(rows / safe, rng), -LEVELS, LEVELS).astype(np.int8)
        return Encoded(self.name, tuple(x.shape), "float32", {VALUES: q.reshape(x.shape), SCALE: scale})

    def decode(self, enc: Encoded) -> np.ndarray:
        q, scale = np.asarray(enc.parts[VALUES]), np.asarray(enc.parts[SCALE], dtype=np.float32)
        rows = _as_rows(q, len(scale)).astype(np.float32) * scale[:, None]
        return rows.reshape(enc.shape)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        return size_of(shape) + 4 * self._rows(tuple(shape))

    def values_shape(self, shape: tuple[int, ...]) -> None:
        return None


def _as_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """``x`` as ``rows`` rows (``reshape(rows, -1)``, which numpy refuses for zero rows)."""
    return x.reshape(rows, x.size // rows if rows else 0)


def int8_from_spec(arg: str | None, option: str) -> Int8:
    if arg is None:
        return Int8()
    if arg not in GRANULARITIES:
        raise spec_error(option, f"int8 scale must be one of {', '.join(GRANULARITIES)} (int8:tensor, int8:channel)",
                         arg)
    return Int8(arg)
