"""Half-width floats: ``fp16`` (IEEE half) and ``bf16`` (bfloat16: float32's exponent, 8 bits of mantissa).

Both send 2 bytes a coordinate (2x smaller than float32), deterministic round-to-nearest-even. ``bf16`` keeps
float32's range (no overflow) with a relative error of at most 2^-8; ``fp16`` is finer (2^-11) but saturates to
inf beyond 65504, so it is refused for a tensor that would overflow. numpy has no bfloat16: the value is the
upper 16 bits of the float32 pattern, rounded.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedrsu.fl.compression.codec import VALUES, Encoded, finite_float32, size_of

FP16_MAX = float(np.finfo(np.float16).max)


@dataclass(frozen=True)
class Fp16:
    """IEEE half precision; relative error at most 2^-11 in the normal range."""

    name: str = "fp16"

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = finite_float32(x, self.name)
        if x.size and float(np.max(np.abs(x))) > FP16_MAX:
            raise ValueError(f"fl.compression: fp16 would overflow (|x| up to {float(np.max(np.abs(x))):.3g} > "
                             f"{FP16_MAX:g}); use bf16")
        return Encoded(self.name, tuple(x.shape), str(x.dtype), {VALUES: x.astype(np.float16)})

    def decode(self, enc: Encoded) -> np.ndarray:
        return np.asarray(enc.parts[VALUES]).astype(np.float32).reshape(enc.shape)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        return 2 * size_of(shape)

    def values_shape(self, shape: tuple[int, ...]) -> None:
        return None


@dataclass(frozen=True)
class Bf16:
    """bfloat16 by round-to-nearest-even of the float32 bits; relative error at most 2^-8."""

    name: str = "bf16"

    def encode(self, x: np.ndarray, rng: np.random.Generator) -> Encoded:
        x = finite_float32(x, self.name)
        bits = np.ascontiguousarray(x).reshape(-1).view(np.uint32)
        rounded = (bits + np.uint32(0x7FFF) + ((bits >> 16) & np.uint32(1))) >> 16  # finite: no uint32 overflow
        return Encoded(self.name, tuple(x.shape), str(x.dtype), {VALUES: rounded.astype(np.uint16).reshape(x.shape)})

    def decode(self, enc: Encoded) -> np.ndarray:
        hi = np.asarray(enc.parts[VALUES]).astype(np.uint32) << 16
        return hi.view(np.float32).reshape(enc.shape)

    def nbytes_for(self, shape: tuple[int, ...]) -> int:
        return 2 * size_of(shape)

    def values_shape(self, shape: tuple[int, ...]) -> None:
        return None
