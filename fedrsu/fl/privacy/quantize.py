"""Fixed-point vectors in the ring Z_(2^bits), where secure aggregation's masks cancel exactly.

A real vector is scaled, rounded to integers and taken mod 2^bits (two's complement); sums of
such vectors wrap in the ring, and as long as the true integer sum lies in
[-2^(bits-1), 2^(bits-1)) it is recovered exactly. :func:`ring_scale` picks the largest scale
for which that holds given a bound on every coordinate of every input, so the only error of a
secure sum is rounding: at most n / (2 * scale) per coordinate for n inputs.
"""
from __future__ import annotations

import numpy as np


def ring_dtype(bits: int) -> np.dtype:
    """The unsigned dtype that holds the ring's elements (sums wrap mod 2^32 or 2^64, then masked)."""
    if not 2 <= bits <= 62:
        raise ValueError(f"bits must be in [2, 62], got {bits}")
    return np.dtype(np.uint32 if bits <= 32 else np.uint64)


def ring_mask(bits: int) -> int:
    return (1 << bits) - 1


def ring_scale(bits: int, total_bound: float, inputs: int) -> float:
    """Scale such that ``inputs`` vectors, whose coordinates' absolute values add up to at most
    ``total_bound`` over the inputs (a number, or one per coordinate), sum without leaving the ring's
    signed range (rounding included)."""
    bound = np.asarray(total_bound, dtype=np.float64)
    if np.any(bound <= 0):
        raise ValueError(f"total_bound must be > 0, got {total_bound}")
    room = (1 << (bits - 1)) - 1 - inputs  # each input's rounding adds at most 1/2
    if room <= 0:
        raise ValueError(f"a {bits}-bit ring cannot hold a sum of {inputs} inputs")
    return room / bound


def quantize(values: np.ndarray, scale: float, bits: int) -> np.ndarray:
    """``round(values * scale)`` as ring elements."""
    ints = np.rint(np.asarray(values, dtype=np.float64) * scale).astype(np.int64)
    return (ints.astype(ring_dtype(bits)) & ring_dtype(bits).type(ring_mask(bits)))


def ring_add(a: np.ndarray, b: np.ndarray, bits: int, sign: int = 1) -> np.ndarray:
    """``a + sign * b`` in the ring (``sign`` is +1 or -1)."""
    out = a + b if sign > 0 else a - b  # unsigned arrays wrap mod 2^32 / 2^64, a multiple of 2^bits
    return out & a.dtype.type(ring_mask(bits))


def dequantize(ring_sum: np.ndarray, scale: float, bits: int) -> np.ndarray:
    """The signed real sum of a ring element (float64)."""
    s = np.asarray(ring_sum).astype(np.uint64) & np.uint64(ring_mask(bits))
    signed = s.astype(np.int64)
    signed = np.where(signed >= (1 << (bits - 1)), signed - (1 << bits), signed)
    return signed.astype(np.float64) / scale
