"""Neighbour search and grouping on point clouds, CPU-first.

Neighbour *indices* come from open3d's nearest-neighbour search (no gradient); distances
and features are then gathered in torch, so gradients are exact (min/top-k back-propagate
only through the selected neighbour). Callers pass clouds already centred (the batching
code centres every pair on its pc1 centroid), which keeps float32 distance maths precise.
"""
from __future__ import annotations

import numpy as np
import open3d.core as o3c
import torch


def _as_numpy(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().to(torch.float32).cpu().numpy())


@torch.no_grad()
def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, M, k) of the ``k`` nearest ``ref`` points of each ``query`` point, nearest first.

    query: (B, M, 3); ref: (B, N, 3). ``k`` must be <= N.
    """
    B, M, _ = query.shape
    N = ref.shape[1]
    if k > N:
        raise ValueError(f"knn: k={k} exceeds the {N} reference points")
    out = np.empty((B, M, k), dtype=np.int64)
    for b in range(B):
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(_as_numpy(ref[b])))
        nns.knn_index()
        idx, _ = nns.knn_search(o3c.Tensor(_as_numpy(query[b])), k)
        out[b] = idx.numpy()
    return torch.from_numpy(out)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows of ``x`` (B, N, C) by ``idx`` (B, ...) -> (B, ..., C). Differentiable in ``x``."""
    B, N, C = x.shape
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, C))
    return out.reshape(*idx.shape, C)


def nearest_distance(src: torch.Tensor, dst: torch.Tensor, squared: bool = True) -> torch.Tensor:
    """Distance (B, M) from each ``src`` point to its nearest ``dst`` point (gradient to both)."""
    idx = knn(src, dst, 1)[..., 0]
    diff = src - gather(dst, idx)
    d2 = (diff * diff).sum(-1)
    return d2 if squared else torch.sqrt(d2 + 1e-12)


def random_order(batch: int, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """One random ordering per cloud (B, N); nested sampling levels are its prefixes."""
    return torch.stack([torch.randperm(n, generator=generator) for _ in range(batch)])


def three_nn_interpolate(dst_xyz: torch.Tensor, src_xyz: torch.Tensor, src_feat: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation of ``src_feat`` (B, S, C) at ``dst_xyz`` (B, D, 3) from 3 neighbours."""
    k = min(3, src_xyz.shape[1])
    idx = knn(dst_xyz, src_xyz, k)
    d = torch.sqrt(((dst_xyz.unsqueeze(2) - gather(src_xyz, idx)) ** 2).sum(-1) + 1e-12).clamp_min(1e-10)
    w = 1.0 / d
    w = w / w.sum(-1, keepdim=True)
    return (gather(src_feat, idx) * w.unsqueeze(-1)).sum(2)
