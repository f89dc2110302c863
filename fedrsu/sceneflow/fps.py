"""Farthest-point sampling (FPS): the order every backbone's set-abstraction levels sample from.

:func:`farthest_point_order` starts at index 0 as the CUDA kernels of the published networks do;
every prefix of its result is the FPS of that size, so nested levels are slices. On the CPU it is a
numpy loop; on CUDA one of :data:`FPS_BACKENDS`, chosen at first use after a self-check against the
CPU path on clouds full of ties and duplicates (:func:`fps_backend`, :func:`fps_fallback_reasons`):
a Triton kernel, the torch loop captured as a CUDA graph, or the plain torch loop. Any backend that
fails or disagrees falls back to the next, and says why.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

_log = logging.getLogger(__name__)


def as_numpy(x: torch.Tensor) -> np.ndarray:
    """A float32, C-contiguous numpy copy of ``x`` (on the CPU)."""
    return np.ascontiguousarray(x.detach().to(torch.float32).cpu().numpy())



def _fps_numpy(xyz: np.ndarray, m: int) -> np.ndarray:
    """FPS of every cloud at once on coordinate planes (3, B, N) with preallocated buffers."""
    B, N, _ = xyz.shape
    planes = np.ascontiguousarray(xyz.transpose(2, 0, 1))
    out = np.zeros((B, m), dtype=np.int64)
    dist = np.full((B, N), np.inf, dtype=np.float32)
    d, t = np.empty((B, N), dtype=np.float32), np.empty((B, N), dtype=np.float32)
    rows, far = np.arange(B), np.zeros(B, dtype=np.int64)
    for i in range(1, m):
        centre = planes[:, rows, far]  # (3, B)
        np.subtract(planes[0], centre[0][:, None], out=d)
        np.multiply(d, d, out=d)
        for c in (1, 2):
            np.subtract(planes[c], centre[c][:, None], out=t)
            np.multiply(t, t, out=t)
            d += t
        np.minimum(dist, d, out=dist)
        far = dist.argmax(1)
        out[:, i] = far
    return out


def _fps_loop(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """The FPS loop in torch: 7 launches per sample, no host synchronisation (so it can be captured).

    Same float32 arithmetic as :func:`_fps_numpy` (``(dx*dx + dy*dy) + dz*dz``, one op at a
    time) and ``torch.argmax``'s first maximum, so it returns numpy's indices on any device.
    """
    B, N, _ = xyz.shape
    planes = xyz.detach().float().permute(2, 0, 1).contiguous()  # (3, B, N)
    order = torch.zeros(m, B, dtype=torch.long, device=xyz.device)  # row i: the i-th sample of every cloud
    dist = torch.full((B, N), float("inf"), device=xyz.device)
    diff, d = torch.empty_like(planes), torch.empty_like(dist)
    for i in range(1, m):
        centre = planes.gather(2, order[i - 1].view(1, B, 1).expand(3, B, 1))
        torch.sub(planes, centre, out=diff)
        diff.mul_(diff)
        torch.add(diff[0], diff[1], out=d)
        d.add_(diff[2])
        torch.minimum(dist, d, out=dist)
        torch.argmax(dist, 1, out=order[i])
    return order.t().contiguous()


@torch.no_grad()
def farthest_point_order_torch(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """:func:`farthest_point_order` as a plain torch loop (any device; the last CUDA fallback)."""
    return _fps_loop(xyz, m)


# --------------------------------------------------------------------------- FPS on CUDA

FPS_BACKENDS = ("triton", "cuda-graph", "torch-loop")
_FPS_ENV = "FEDRSU_FPS"  # force a CUDA FPS backend (one of FPS_BACKENDS) or "auto"
_TRITON_MAX_BLOCK = 8192  # points a program keeps in registers; larger clouds loop over tiles in global memory


@dataclass
class _FpsState:
    """The CUDA FPS backend chosen at first use, and why the ones before it were not taken."""

    backend: str | None = None
    why: dict[str, str] = field(default_factory=dict)


_STATE = _FpsState()


def _build_triton_kernel() -> Any:
    """The Triton FPS kernel (compiled per BLOCK / tiling on first launch).

    One program per cloud: the cloud and its running minimum distance stay in registers
    (``ONE_TILE``: N <= BLOCK) or in a global scratch row swept tile by tile; the loop over
    the m samples runs inside the kernel. The argmax is a max followed by the lowest index
    attaining it, so ties go to the lowest index as in numpy.
    """
    import triton
    import triton.language as tl

    @triton.jit
    def fps_kernel(xyz_ptr, out_ptr, dist_ptr, N, M, BLOCK: tl.constexpr, ONE_TILE: tl.constexpr):
        b = tl.program_id(0).to(tl.int64)
        pts = xyz_ptr + b * N * 3
        out = out_ptr + b * M
        offs = tl.arange(0, BLOCK)
        far = tl.full([], 0, tl.int32)
        tl.store(out, far.to(tl.int64))
        if ONE_TILE:
            valid = offs < N
            x = tl.load(pts + offs * 3, mask=valid, other=0.0)
            y = tl.load(pts + offs * 3 + 1, mask=valid, other=0.0)
            z = tl.load(pts + offs * 3 + 2, mask=valid, other=0.0)
            dist = tl.where(valid, float("inf"), -1.0)  # padding lanes never win
            for i in range(1, M):
                cx = tl.load(pts + far * 3)
                cy = tl.load(pts + far * 3 + 1)
                cz = tl.load(pts + far * 3 + 2)
                dx = x - cx
                d = dx * dx
                dy = y - cy
                d = d + dy * dy
                dz = z - cz
                d = d + dz * dz
                dist = tl.minimum(dist, d)
                best = tl.max(dist, axis=0)
                far = tl.min(tl.where(dist == best, offs, BLOCK), axis=0)
                tl.store(out + i, far.to(tl.int64))
        else:
            scratch = dist_ptr + b * N  # filled with +inf by the caller
            for i in range(1, M):
                cx = tl.load(pts + far * 3)
                cy = tl.load(pts + far * 3 + 1)
                cz = tl.load(pts + far * 3 + 2)
                best_v = tl.full([], -1.0, tl.float32)
                best_i = tl.full([], 0, tl.int32)
                for start in range(0, N, BLOCK):
                    idx = start + offs
                    valid = idx < N
                    x = tl.load(pts + idx * 3, mask=valid, other=0.0)
                    y = tl.load(pts + idx * 3 + 1, mask=valid, other=0.0)
                    z = tl.load(pts + idx * 3 + 2, mask=valid, other=0.0)
                    dx = x - cx
                    d = dx * dx
                    dy = y - cy
                    d = d + dy * dy
                    dz = z - cz
                    d = d + dz * dz
                    dd = tl.minimum(tl.load(scratch + idx, mask=valid, other=-1.0), d)
                    tl.store(scratch + idx, dd, mask=valid)
                    tile_best = tl.max(dd, axis=0)
                    tile_far = tl.min(tl.where(dd == tile_best, idx, N), axis=0)
                    take = tile_best > best_v  # strictly greater: an earlier tile keeps a tie
                    best_i = tl.where(take, tile_far, best_i)
                    best_v = tl.where(take, tile_best, best_v)
                far = best_i
                tl.store(out + i, far.to(tl.int64))
                tl.debug_barrier()

    return fps_kernel


@functools.cache
def _triton_kernel() -> Any:
    return _build_triton_kernel()


def _fps_triton(xyz: torch.Tensor, m: int, kernel: Any = None) -> torch.Tensor:
    """FPS by the Triton kernel (a CUDA tensor; a CPU tensor under ``TRITON_INTERPRET=1``)."""
    kernel = kernel or _triton_kernel()
    B, N, _ = xyz.shape
    x = xyz.detach().float().contiguous()
    out = torch.empty(B, m, dtype=torch.long, device=x.device)
    block = min(1 << max(0, N - 1).bit_length(), _TRITON_MAX_BLOCK)
    one_tile = block >= N
    scratch = x.new_empty(1) if one_tile else torch.full((B, N), float("inf"), device=x.device)
    warps = 4 if block <= 1024 else 8 if block <= 4096 else 16
    # no fused multiply-add: the kernel rounds like numpy, so it picks the same points
    kernel[(B,)](x, out, scratch, N, m, BLOCK=block, ONE_TILE=one_tile, num_warps=warps, enable_fp_fusion=False)
    return out


class _CapturedFPS:
    """The torch FPS loop captured once as a CUDA graph for one (B, N, m, device); replayed per call."""

    def __init__(self, B: int, N: int, m: int, device: torch.device):
        self.xyz = torch.zeros(B, N, 3, device=device)
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side), torch.autocast("cuda", enabled=False):
            _fps_loop(self.xyz, m)  # warm-up outside the capture
        torch.cuda.current_stream(device).wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), torch.autocast("cuda", enabled=False):
            self.out = _fps_loop(self.xyz, m)

    def __call__(self, xyz: torch.Tensor) -> torch.Tensor:
        self.xyz.copy_(xyz)
        self.graph.replay()
        return self.out.clone()


_GRAPHS: dict[tuple, _CapturedFPS] = {}  # a cache: one captured graph per (B, N, m, device)
_MAX_GRAPHS = 32  # distinct shapes kept (an epoch's last, smaller batch is one more)


def _fps_graph(xyz: torch.Tensor, m: int) -> torch.Tensor:
    B, N, _ = xyz.shape
    if m == 1:
        return torch.zeros(B, 1, dtype=torch.long, device=xyz.device)
    key = (B, N, m, xyz.device)
    if key not in _GRAPHS:
        if len(_GRAPHS) >= _MAX_GRAPHS:
            _GRAPHS.pop(next(iter(_GRAPHS)))
        _GRAPHS[key] = _CapturedFPS(B, N, m, xyz.device)
    return _GRAPHS[key](xyz.detach().float())


_FPS_IMPLS: dict[str, Callable[[torch.Tensor, int], torch.Tensor]] = {
    "triton": _fps_triton, "cuda-graph": _fps_graph, "torch-loop": _fps_loop}


def _fps_self_check(impl: Callable[[torch.Tensor, int], torch.Tensor], device: torch.device) -> None:
    """Raise unless ``impl`` returns numpy's FPS on a small cloud with duplicates on ``device``."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 700, 3, generator=g) * 5
    x[:, 350:] = x[:, :350]  # duplicates: ties once every point is chosen
    x[1] = x[1].round()  # integer grid: many exactly equal distances
    big = torch.randn(1, _TRITON_MAX_BLOCK + 300, 3, generator=g) * 20  # more points than one Triton tile
    for cloud, m in ((x, 500), (big, 64)):
        want = torch.from_numpy(_fps_numpy(as_numpy(cloud), m))
        got = impl(cloud.to(device), m).cpu()
        if not torch.equal(got, want):
            raise RuntimeError(f"returned other indices than the CPU path ({int((got != want).sum())} of {want.numel()} "
                               f"differ at B,N,m={tuple(cloud.shape[:2]) + (m,)})")


def fps_disagreement(backend: str, device: torch.device | str) -> str | None:
    """None if CUDA FPS ``backend`` returns the CPU path's indices on clouds full of ties and
    duplicates on ``device``, else what went wrong (the check :func:`fps_backend` runs first)."""
    device = torch.device(device)
    try:
        with torch.cuda.device(device) if device.type == "cuda" else contextlib.nullcontext():
            _fps_self_check(_FPS_IMPLS[backend], device)
    except Exception as exc:  # noqa: BLE001 -- reported, not raised
        return f"{type(exc).__name__}: {exc}"[:300]
    return None


def _select_fps_backend(device: torch.device) -> str:
    forced = os.environ.get(_FPS_ENV, "auto")
    if forced != "auto" and forced not in FPS_BACKENDS:
        raise ValueError(f"{_FPS_ENV}={forced!r}: must be auto or one of {', '.join(FPS_BACKENDS)}")
    candidates = FPS_BACKENDS if forced == "auto" else (forced,)
    why: dict[str, str] = {}
    for name in candidates[:-1] if forced == "auto" else ():
        problem = fps_disagreement(name, device)  # any failure (no triton, compile error, capture error) falls back
        if problem is None:
            return _announce(name, why)
        why[name] = problem
    return _announce(candidates[-1], why)


def _announce(name: str, why: dict[str, str]) -> str:
    _STATE.backend, _STATE.why = name, why
    if why:
        reasons = "; ".join(f"{k} unavailable ({v})" for k, v in why.items())
        warnings.warn(f"fedrsu.sceneflow.fps: farthest-point sampling on CUDA uses {name}: {reasons}", RuntimeWarning, stacklevel=4)
    else:
        _log.info("farthest-point sampling on CUDA uses %s", name)
    return name


def fps_backend(device: torch.device | str | None = None) -> str:
    """Which FPS implementation runs on ``device``: ``"numpy"`` on the CPU; on CUDA (the default
    when one is visible) ``"triton"``, ``"cuda-graph"`` or ``"torch-loop"``, chosen at first use."""
    device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return _cuda_fps_backend(device) if device.type == "cuda" else "numpy"


def _cuda_fps_backend(device: torch.device) -> str:
    if _STATE.backend is None:
        _select_fps_backend(device)
    return _STATE.backend


def fps_fallback_reasons() -> dict[str, str]:
    """Why the CUDA backends before :func:`fps_backend`'s were not taken (empty when none failed)."""
    return dict(_STATE.why)


def _fps_cuda(xyz: torch.Tensor, m: int, backend: str | None) -> torch.Tensor:
    name = backend or _cuda_fps_backend(xyz.device)
    try:
        with torch.cuda.device(xyz.device) if xyz.is_cuda else contextlib.nullcontext():  # kernels launch on xyz's GPU
            return _FPS_IMPLS[name](xyz, m)
    except Exception as exc:  # noqa: BLE001 -- e.g. a shape the kernel failed to compile for
        if backend is not None or name == "torch-loop":
            raise
        nxt = FPS_BACKENDS[FPS_BACKENDS.index(name) + 1]
        _announce(nxt, {**_STATE.why, name: f"{type(exc).__name__} at B,N,m={tuple(xyz.shape[:2]) + (m,)}: {exc}"[:300]})
        return _fps_cuda(xyz, m, None)


@torch.no_grad()
def farthest_point_order(xyz: torch.Tensor, m: int, backend: str | None = None) -> torch.Tensor:
    """Indices (B, m) of farthest-point sampling, starting at index 0 like the CUDA kernel.

    Every prefix of the result is itself the FPS of that size, so nested levels are slices.
    ``backend`` picks a CUDA implementation (:data:`FPS_BACKENDS`) instead of :func:`fps_backend`'s.
    """
    B, N, _ = xyz.shape
    if not 1 <= m <= N:
        raise ValueError(f"farthest_point_order: m={m} must be in 1..{N}")
    if xyz.is_cuda:
        return _fps_cuda(xyz, m, backend)
    return torch.from_numpy(_fps_numpy(as_numpy(xyz), m))
