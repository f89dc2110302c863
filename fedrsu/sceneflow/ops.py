"""Neighbour search, sampling, grouping and interpolation on batched point clouds.

Indices come from open3d's KD-tree search (``open3d.core.nns``) on CPU tensors, or from
a dense (chunked) torch search on CUDA tensors, always without gradient. CPU tensors take the
dense search too where it is the faster one (the default ``auto``): a kNN of at most
:data:`KNN_DENSE_MAX_ENTRIES` and a ball query of at most :data:`BALL_DENSE_MAX_ENTRIES` query x
reference points per cloud, the small searches of the coarse levels; ``FEDRSU_CPU_SEARCH=open3d`` or
``dense`` (:func:`set_cpu_search`) forces one. open3d stays the search for large clouds. Distances and features
are then gathered in torch, so gradients are exact: a min / top-k back-propagates only
through the selected neighbour, exactly as through a dense distance matrix. open3d is
imported by the first CPU search too large for the dense one (:func:`fedrsu.common.tuning.o3d.load_open3d`), not with this
module, so importing the models and losses loads none of it.

The semantics follow the CUDA ops of the reference code (PointNet++ as used by
FlowNet3D, Liu et al. CVPR 2019, FlowStep3D, Kittenplon et al. CVPR 2021, and FedRSU):

- ``knn``: the k nearest reference points, nearest first.
- ``ball_query``: the *first* k reference points in index order with squared distance
  strictly below r^2, padded with the first hit, index 0 when there is none.
- Sampling: one farthest-point ordering (deterministic, starting at index 0) or one
  random ordering per cloud; deeper levels are its prefixes. Farthest-point sampling of
  an FPS-ordered set returns that set's prefix, so this equals the nested FPS calls of
  the published networks.
- ``three_nn_interpolate``: inverse-distance weights 1/d over the 3 nearest, d clamped
  at 1e-10 and the weights normalised.

Ties: the ball query and FPS are defined by index order, so every path returns the same
indices (FPS: argmax ties go to the lowest index, as numpy's argmax). kNN among exactly
equidistant points (e.g. duplicates) is not: open3d orders them its own way, the dense
search by index within the selected k; the neighbour *distances* are the same on all paths.
``auto`` picks the path from the clouds' sizes alone, so every process (an actor, the in-process
reference, Flower's harness) searches a given cloud the same way and gets the same indices.

Farthest-point sampling on CUDA is one Triton kernel (one program per cloud, the running
minimum distance kept on chip, the m samples looped inside), else a CUDA-graph replay of the
torch loop, else the plain loop; :func:`fps_backend` says which (``FEDRSU_FPS`` forces one).

Float32 distance maths loses precision at LiDAR coordinates (~2e-4 m^2 at 40 m for the
|a|^2+|b|^2-2ab trick); :func:`centre_clouds` moves a pair to its pc1 centroid first.
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch

from fedrsu.common.tuning.o3d import load_open3d
from fedrsu.sceneflow.fps import as_numpy, farthest_point_order

SAMPLING_METHODS = ("fps", "random")
# query x reference entries per chunk of the dense search: each chunk holds two float32 (or a
# float32 and an int32) tensors of that many entries, 2 x 256 MiB on a GPU (B=32 x 8192 x 8192,
# 2^31 entries, is then 32 chunks of 256 query rows); on the CPU 2^16 entries (256 KiB per float32
# tensor) stay in a core's L2 cache: a 2 x 512 x 512 kNN (k 1) took 2.0 ms instead of 4.5 ms with
# 2^24-entry chunks (1 thread). Chunks do not change results.
_DENSE_CHUNK_CUDA = 1 << 26
_DENSE_CHUNK_CPU = 1 << 16
_log = logging.getLogger(__name__)
CPU_SEARCHES = ("auto", "open3d", "dense")
_CPU_SEARCH_ENV = "FEDRSU_CPU_SEARCH"  # "open3d" / "dense": force one CPU search (default "auto")
# ``auto``: the dense search for at most this many query x reference points per cloud, open3d above.
# Measured on the vs_flower workload's clouds, 1 thread (``python bench/ops.py``: its per-search table; the
# training-step table checks the choice): the dense kNN wins up to 128 x 32 points (0.59 against 1.59 ms)
# and loses from 512 x 128 (3.1 against 1.4 ms); the dense ball query wins up to 128 x 512 (2.6 against 9.8 ms:
# open3d's radius search returns every hit, and a 0.5 m ball of these clouds holds many), and lost at 256 x 1,024
# (4.1 against 2.0 ms on compact LiDAR-like clouds).
KNN_DENSE_MAX_ENTRIES = 128 * 32
BALL_DENSE_MAX_ENTRIES = 128 * 512


@dataclass
class _SearchState:
    """This module's one mutable setting (the module-level state style of fedrsu: run-time settings in one
    ``_STATE`` object; values computed once behind ``functools.cache``; registries and caches as dicts)."""

    cpu_search: str | None = None  # set_cpu_search's choice, over the environment's


_STATE = _SearchState()


def set_cpu_search(name: str | None) -> str:
    """Search CPU tensors with ``"auto"`` (the default: dense up to :data:`KNN_DENSE_MAX_ENTRIES` /
    :data:`BALL_DENSE_MAX_ENTRIES`, else open3d), ``"open3d"`` (KD-tree, every size) or ``"dense"`` (the GPU path's torch search: for a
    machine without open3d, or as a reference); None: back to ``FEDRSU_CPU_SEARCH``'s choice.
    Returns the previous setting (None: it was unset)."""
    if name is not None and name not in CPU_SEARCHES:
        raise ValueError(f"CPU search must be one of {CPU_SEARCHES}, got {name!r}")
    previous, _STATE.cpu_search = _STATE.cpu_search, name
    return previous


@contextmanager
def cpu_search(name: str | None) -> Iterator[None]:
    """:func:`set_cpu_search` ``name`` for the block, then back to the previous setting."""
    previous = set_cpu_search(name)
    try:
        yield
    finally:
        set_cpu_search(previous)


def cpu_search_backend() -> str:
    """How :func:`knn` and :func:`ball_query` search CPU tensors: ``"auto"``, ``"open3d"`` or ``"dense"``."""
    name = _STATE.cpu_search or os.environ.get(_CPU_SEARCH_ENV, "auto")
    if name not in CPU_SEARCHES:
        raise ValueError(f"{_CPU_SEARCH_ENV}={name!r}: must be one of {', '.join(CPU_SEARCHES)}")
    return name


def dense_searches_cpu(op: str, n_query: int, n_ref: int) -> bool:
    """True when a CPU ``op`` (``"knn"`` or ``"ball_query"``) of ``n_query`` x ``n_ref`` points per cloud
    takes the dense path."""
    name = cpu_search_backend()
    limit = KNN_DENSE_MAX_ENTRIES if op == "knn" else BALL_DENSE_MAX_ENTRIES
    return name == "dense" or (name == "auto" and n_query * n_ref <= limit)


def cpu_searches_need_open3d(num_points: int) -> bool:
    """Whether work on clouds of ``num_points`` points searches with open3d on the CPU (the losses search a
    whole cloud against a whole cloud): what a client actor loads up front."""
    return not dense_searches_cpu("knn", num_points, num_points)


def _open3d_core(op: str, query: torch.Tensor, ref: torch.Tensor) -> Any | None:
    """``open3d.core`` for a CPU search, or None where the dense search answers (CUDA tensors, or
    :func:`dense_searches_cpu`)."""
    if query.is_cuda or dense_searches_cpu(op, query.shape[1], ref.shape[1]):
        return None
    try:
        return load_open3d().core
    except ImportError as exc:
        raise ImportError(f"{exc}; CPU neighbour searches need open3d, or {_CPU_SEARCH_ENV}=dense "
                          "(fedrsu.sceneflow.ops.set_cpu_search) for the slower dense torch search") from exc


def _check_clouds(name: str, query: torch.Tensor, ref: torch.Tensor) -> None:
    if query.dim() != 3 or ref.dim() != 3 or query.shape[-1] != 3 or ref.shape[-1] != 3:
        raise ValueError(f"{name}: expected (B, M, 3) and (B, N, 3) clouds, got {tuple(query.shape)} and {tuple(ref.shape)}")
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"{name}: batch sizes differ ({query.shape[0]} vs {ref.shape[0]})")


def _dense_sq_dist(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Exact squared distances (B, M, N) from coordinate differences, ``(dx*dx + dy*dy) + dz*dz``.

    One elementwise op at a time (no fused multiply-add, no (B, M, N, 3) temporary): the
    float32 rounding of numpy's CPU re-check, on any device.
    """
    d = query[..., 0:1] - ref[..., 0].unsqueeze(1)
    d.mul_(d)
    t = torch.empty_like(d)
    for c in (1, 2):
        torch.sub(query[..., c:c + 1], ref[..., c].unsqueeze(1), out=t)
        t.mul_(t)
        d.add_(t)
    return d


def _row_chunks(query: torch.Tensor, n_ref: int) -> list[slice]:
    chunk = _DENSE_CHUNK_CUDA if query.is_cuda else _DENSE_CHUNK_CPU
    step = max(1, chunk // max(1, n_ref * query.shape[0]))
    return [slice(s, s + step) for s in range(0, query.shape[1], step)]


def _nearest_first(d: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` smallest entries of each row of ``d``, nearest first; equal
    distances among the selected in index order (argmin's lowest index for ``k`` = 1)."""
    if k == 1:
        return d.argmin(-1, keepdim=True)
    vals, idx = d.topk(k, dim=-1, largest=False, sorted=True)
    if not bool((vals[..., 1:] == vals[..., :-1]).any()):
        return idx  # no equal distances among the selected: topk's order is already the answer
    idx, perm = idx.sort(-1)  # index order, then a stable sort by distance: ties by index
    vals = vals.gather(-1, perm)
    perm = vals.sort(dim=-1, stable=True).indices
    return idx.gather(-1, perm)


@torch.no_grad()
def knn_dense(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Brute-force :func:`knn` in torch (any device); the reference for tests and the GPU path."""
    _check_clouds("knn", query, ref)
    q, r = query.float(), ref.float()
    out = torch.empty(*q.shape[:2], k, dtype=torch.long, device=q.device)
    for s in _row_chunks(q, r.shape[1]):
        out[:, s] = _nearest_first(_dense_sq_dist(q[:, s], r), k)
    return out


@torch.no_grad()
def knn(query: torch.Tensor, ref: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, M, k) of the ``k`` nearest ``ref`` points of each ``query`` point, nearest first.

    query: (B, M, 3); ref: (B, N, 3); ``k`` must be <= N.
    """
    _check_clouds("knn", query, ref)
    B, M, _ = query.shape
    N = ref.shape[1]
    if not 1 <= k <= N:
        raise ValueError(f"knn: k={k} must be in 1..{N} (the number of reference points)")
    o3c = _open3d_core("knn", query, ref)
    if o3c is None:
        return knn_dense(query, ref, k)
    out = np.empty((B, M, k), dtype=np.int64)
    for b in range(B):
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(as_numpy(ref[b])))
        nns.knn_index()
        idx, _ = nns.knn_search(o3c.Tensor(as_numpy(query[b])), k)
        out[b] = idx.numpy()
    return torch.from_numpy(out)


def _first_k_per_row(rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int, k: int) -> np.ndarray:
    """(n_rows, k) table of the ``k`` smallest ``cols`` of each row, padded with the row's first, 0 if empty."""
    key = np.sort(rows.astype(np.int64) * n_cols + cols)
    rows, cols = key // n_cols, key % n_cols
    counts = np.bincount(rows, minlength=n_rows)
    starts = np.cumsum(counts) - counts
    pos = np.arange(len(key)) - starts[rows]
    sel = pos < k
    out = np.full((n_rows, k), -1, dtype=np.int64)
    out[rows[sel], pos[sel]] = cols[sel]
    first = np.where(counts > 0, out[:, 0], 0)
    return np.where(out < 0, first[:, None], out)


@torch.no_grad()
def ball_query_dense(query: torch.Tensor, ref: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Brute-force :func:`ball_query` in torch (any device); the reference for tests and the GPU path."""
    _check_clouds("ball_query", query, ref)
    q, r = query.float(), ref.float()
    B, M, N = q.shape[0], q.shape[1], r.shape[1]
    r2 = float(np.float32(radius) * np.float32(radius))  # float32 r^2, as the CPU re-check
    kk = min(k, N)
    ar = torch.arange(N, dtype=torch.int32, device=q.device)  # int32 candidates: half an int64 chunk
    out = torch.empty(B, M, k, dtype=torch.long, device=q.device)
    for s in _row_chunks(q, N):
        d2 = _dense_sq_dist(q[:, s], r)
        cand = torch.where(d2 < r2, ar, N)
        del d2
        first_k = cand.topk(kk, dim=-1, largest=False, sorted=True).values.long()
        del cand
        head = torch.where(first_k[..., :1] < N, first_k[..., :1], 0)
        out[:, s, :kk] = torch.where(first_k < N, first_k, head)
        if kk < k:
            out[:, s, kk:] = head
    return out


@torch.no_grad()
def ball_query(query: torch.Tensor, ref: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Indices (B, M, k): the first ``k`` ``ref`` points (in index order) with d^2 < radius^2.

    Slots beyond the hits repeat the first hit; a query without hits gets index 0 (the
    PointNet++ CUDA kernel's behaviour). Candidates come from an open3d radius search and
    are re-checked with the exact float32 difference formula, so the output equals
    :func:`ball_query_dense`.
    """
    _check_clouds("ball_query", query, ref)
    if radius <= 0 or k < 1:
        raise ValueError(f"ball_query: radius must be > 0 and k >= 1, got radius={radius}, k={k}")
    o3c = _open3d_core("ball_query", query, ref)
    if o3c is None:
        return ball_query_dense(query, ref, radius, k)
    B, M, _ = query.shape
    N = ref.shape[1]
    r2 = np.float32(radius) * np.float32(radius)
    out = np.empty((B, M, k), dtype=np.int64)
    for b in range(B):
        q, r = as_numpy(query[b]), as_numpy(ref[b])
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(r))
        search_r = float(radius) * (1 + 1e-5) + 1e-6
        nns.fixed_radius_index(search_r)
        idx, _, splits = nns.fixed_radius_search(o3c.Tensor(q), search_r, False)
        cols = idx.numpy().astype(np.int64)
        rows = np.repeat(np.arange(M), np.diff(splits.numpy()))
        diff = q[rows] - r[cols]
        keep = ((diff * diff).sum(1, dtype=np.float32)) < r2
        out[b] = _first_k_per_row(rows[keep], cols[keep], M, N, k)
    return torch.from_numpy(out)


def batch_rows(idx: torch.Tensor, n: int) -> torch.Tensor:
    """Indices ``idx`` (B, ...) into clouds of ``n`` points as flat rows of the (B * n, C) view."""
    B = idx.shape[0]
    return (idx + (torch.arange(B, device=idx.device) * n).view(B, *([1] * (idx.dim() - 1)))).reshape(-1)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of ``x`` (B, N, C) at ``idx`` (B, ...) -> (B, ..., C). Differentiable in ``x``.

    Rows are copied whole (``index_select`` on the flattened batch), which is about twice as
    fast as an element-wise ``torch.gather`` forward and backward.
    """
    B, N, C = x.shape
    return x.reshape(B * N, C).index_select(0, batch_rows(idx, N)).view(*idx.shape, C)


def group(xyz: torch.Tensor, centres: torch.Tensor, idx: torch.Tensor, feat: torch.Tensor | None = None) -> torch.Tensor:
    """Grouped neighbourhoods (B, M, k, 3 [+C]): ``[xyz_j - centre_i, feat_j]`` for j in ``idx`` (B, M, k)."""
    rel = gather(xyz, idx) - centres.unsqueeze(2)
    return rel if feat is None else torch.cat([rel, gather(feat, idx)], -1)


def nearest_distance(src: torch.Tensor, dst: torch.Tensor, squared: bool = True) -> torch.Tensor:
    """Distance (B, M) from each ``src`` point to its nearest ``dst`` point (gradient to both)."""
    idx = knn(src, dst, 1)[..., 0]
    diff = src - gather(dst, idx)
    d2 = (diff * diff).sum(-1)
    return d2 if squared else torch.sqrt(d2 + 1e-12)


def three_nn_weights(dst_xyz: torch.Tensor, src_xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbours (B, D, 3) of ``dst_xyz`` in ``src_xyz`` and their normalised inverse-distance weights."""
    k = min(3, src_xyz.shape[1])
    idx = knn(dst_xyz, src_xyz, k)
    d = torch.sqrt(((dst_xyz.unsqueeze(2) - gather(src_xyz, idx)) ** 2).sum(-1) + 1e-20).clamp_min(1e-10)
    w = 1.0 / d
    return idx, w / w.sum(-1, keepdim=True)


def interpolate(src_feat: torch.Tensor, idx: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum (B, D, C) of ``src_feat`` (B, S, C) rows at ``idx`` (B, D, k) with ``weights`` (B, D, k)."""
    return (gather(src_feat, idx) * weights.unsqueeze(-1)).sum(2)


def three_nn_interpolate(dst_xyz: torch.Tensor, src_xyz: torch.Tensor, src_feat: torch.Tensor) -> torch.Tensor:
    """Inverse-distance interpolation of ``src_feat`` (B, S, C) at ``dst_xyz`` (B, D, 3) from 3 neighbours."""
    return interpolate(src_feat, *three_nn_weights(dst_xyz, src_xyz))


def random_order(batch: int, n: int, generator: torch.Generator | None = None, m: int | None = None) -> torch.Tensor:
    """One random ordering per cloud (B, m or n); nested sampling levels are its prefixes."""
    m = n if m is None else m
    return torch.stack([torch.randperm(n, generator=generator)[:m] for _ in range(batch)])


def check_sampling(method: str) -> str:
    """``method`` if it is a known sampling method, else a ValueError naming the known ones."""
    if method not in SAMPLING_METHODS:
        raise ValueError(f"unknown sampling method '{method}'; known: {', '.join(SAMPLING_METHODS)}")
    return method


_EVAL_SEED = 0x5F3D  # fixed generator for random sampling outside training: reproducible evaluation


def sample_order(xyz: torch.Tensor, m: int, method: str = "fps", training: bool = True) -> torch.Tensor:
    """Indices (B, m) of one sampling order per cloud: ``"fps"`` or ``"random"``.

    ``"random"`` draws from torch's global RNG while training (seeded by the caller) and
    from a fixed generator otherwise, so evaluation is reproducible.
    """
    if method == "fps":
        return farthest_point_order(xyz, m)
    check_sampling(method)
    gen = None if training else torch.Generator().manual_seed(_EVAL_SEED)
    return random_order(xyz.shape[0], xyz.shape[1], gen, m).to(xyz.device)


def centre_clouds(pc1: torch.Tensor, pc2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Shift each pair to the centroid of its pc1 (computed in float64): (pc1, pc2, centre (B, 1, 3)).

    Flow is translation invariant, so it is unchanged; add ``centre`` back to recover positions.
    """
    centre = pc1.double().mean(1, keepdim=True)
    return (pc1.double() - centre).to(pc1.dtype), (pc2.double() - centre).to(pc2.dtype), centre.to(pc1.dtype)
