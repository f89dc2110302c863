"""Clipping a client's update to an L2 norm, fixed or adaptive.

Fixed clipping is DP-FedAvg's (McMahan, Ramage, Talwar and Zhang, "Learning Differentially
Private Recurrent Language Models", ICLR 2018): the update vector Delta is scaled by
min(1, C / ||Delta||), so no client moves the sum by more than C.

Adaptive clipping follows Andrew, Thakkar, McMahan and Ramaswamy, "Differentially Private
Learning with Adaptive Clipping", NeurIPS 2021 (Algorithm 1, geometric update): each client
also reports b = 1[||Delta|| <= C]; the server estimates the unclipped share b_bar from the
noisy sum of the b's over the expected number of clients and moves
C <- C * exp(-eta_C * (b_bar - gamma)) towards the gamma-quantile of the update norms.
"""
from __future__ import annotations

import math

import numpy as np


def l2_clip(vector: np.ndarray, clip_norm: float) -> tuple[np.ndarray, float]:
    """``vector`` scaled to L2 norm at most ``clip_norm`` (float64), and its norm before clipping."""
    v = np.asarray(vector, dtype=np.float64)
    norm = float(np.linalg.norm(v))
    if norm > clip_norm:
        v = v * (clip_norm / norm)
    return v, norm


def group_clip(vector: np.ndarray, in_second: np.ndarray, norms: tuple[float, float]) -> tuple[np.ndarray, float]:
    """Per-group clipping (McMahan et al. 2018's per-layer clipping with two groups): the coordinates outside
    ``in_second`` (a boolean mask: the parameters) to ``norms[0]``, those inside (the buffers) to ``norms[1]``;
    returns the clipped vector and the first group's norm before clipping."""
    v = np.asarray(vector, dtype=np.float64).copy()
    first, norm = l2_clip(v[~in_second], norms[0])
    v[~in_second] = first
    v[in_second] = l2_clip(v[in_second], norms[1])[0]
    return v, norm


def adaptive_clip_norm(clip_norm: float, unclipped_share: float, target_quantile: float, lr: float) -> float:
    """The next round's clip norm (Andrew et al. 2021, geometric update); ``unclipped_share`` is the
    noisy estimate of the share of updates with norm <= ``clip_norm`` (it may lie outside [0, 1])."""
    return float(clip_norm * math.exp(-lr * (unclipped_share - target_quantile)))
