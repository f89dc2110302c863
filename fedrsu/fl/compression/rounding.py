"""Stochastic rounding: ``y`` to ``floor(y)`` or ``floor(y) + 1`` with the probability of its fractional part.

``E[round(y)] = y`` (unbiased), ``|round(y) - y| < 1`` and ``Var = p (1 - p) <= 1/4`` per coordinate, ``p`` the
fractional part: the rounding that keeps low-precision SGD convergent (Gupta et al., "Deep learning with limited
numerical precision", ICML 2015) and that QSGD's levels use (Alistarh et al., NeurIPS 2017). The uniforms come
from the caller's seeded generator, so a round's encoding is reproducible.
"""
from __future__ import annotations

import numpy as np


def stochastic_round(y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``y`` (float32) rounded stochastically to integers, still as float32 (the caller picks the integer dtype)."""
    low = np.floor(y)
    up = rng.random(y.shape, dtype=np.float32) < (y - low)
    return low + up
