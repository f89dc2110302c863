"""PointNet++-style building blocks shared by the backbones (Qi et al., NeurIPS 2017).

Point features are channel-last, (B, N, C); neighbourhoods are (B, M, k, C). A 1x1
convolution of the published networks is a :class:`Dense` layer (a ``Linear`` over the
channel axis, then optional BatchNorm over every point / neighbour, then activation), so
parameter counts and the function computed match the Conv1d/Conv2d originals.

:class:`NeighbourhoodMLP` has two paths computing the same function with the same parameters
(the state dicts are interchangeable), chosen by its ``fused`` attribute:

- textbook (``fused=False``, :meth:`NeighbourhoodMLP.textbook`): group ``[xyz_j - c_i, f_j, g_i]``,
  then per neighbour Linear, ``nn.BatchNorm1d`` and the activation, then ``max`` over neighbours,
  as the published networks do. It is the specification the fused path is tested against
  (``tests/test_layers.py``) and what the published network's FLOPs are counted on;
- fused (the default): two autograd kernels. The first layer is evaluated per *point* and
  gathered (:class:`_GatherShift`): for input ``[xyz_j - c_i, f_j, g_i]`` the first linear map
  equals ``W_s [xyz_j, f_j] + (b + W_g g_i - W_x c_i)``, exact and N instead of M*k rows; the
  last layer's BatchNorm + ReLU + max-pool normalises only the pooled values
  (:class:`_NormActMax`), with ATen's one-pass batch statistics (a FlowStep3D ``paper`` step at
  4096 points 2.4 -> 1.95 s, ``docs/ARCHITECTURE.md``).

The switch: the backbone option ``fused`` (``build_backbone(..., fused=False)``, or
``model.options: {fused: false}`` in a config), :func:`use_fused_kernels` on a built model, or
``FEDRSU_FUSED=0`` in a process's environment (the default of every layer built there). The
fused kernels can go if the textbook path becomes as fast (compare both with ``bench/backbones.py``).
"""
from __future__ import annotations

import os
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from fedrsu.sceneflow import ops

LEAKY_SLOPE = 0.1  # PointPWC-Net's LeakyReLU rate
FUSED_ENV = "FEDRSU_FUSED"  # "0" (or false/no/off): layers built in this process take the textbook path


def fused_default() -> bool:
    """Whether new :class:`NeighbourhoodMLP` layers use the fused kernels (``FEDRSU_FUSED``, default on)."""
    return os.environ.get(FUSED_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


def _activate(x: torch.Tensor, act: str | None) -> torch.Tensor:
    inplace = x._base is None  # in place on a view would make autograd copy slices back
    if act == "relu":
        return F.relu(x, inplace=inplace)
    if act == "leaky":
        return F.leaky_relu(x, LEAKY_SLOPE, inplace=inplace)
    if act is None:
        return x
    raise ValueError(f"unknown activation '{act}'")


def norm_act(y: torch.Tensor, norm: nn.Module | None, act: str | None) -> torch.Tensor:
    """BatchNorm over every row of channel-last ``y`` (..., C), then the activation."""
    if norm is None:
        return _activate(y, act)
    shape = y.shape
    return _activate(norm(y.reshape(-1, shape[-1])), act).view(shape)


def max_with_rows(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Max over the neighbour axis of contiguous ``y`` (B, M, k, C): values (B, M, C) and, for each,
    the row ``m * k + j`` of ``y.view(B, M * k, C)`` that holds it (the first of equal values).

    Runs as a (1, k) max-pool on ``y`` seen as a channels-last image (N=B, H=M, W=k), whose
    vectorised kernel is ~8x faster than ``y.max(2)`` with indices on this strided axis.
    """
    B, M, k, C = y.shape
    values, rows = F.max_pool2d(y.permute(0, 3, 1, 2), (1, k), return_indices=True)  # (B, C, M, 1), NHWC memory
    return values.squeeze(3).permute(0, 2, 1), rows.squeeze(3).permute(0, 2, 1)  # (B, M, C), contiguous


def max_over_neighbours(x: torch.Tensor) -> torch.Tensor:
    """``x.max(2).values`` for neighbourhoods (B, M, k, C): rows found by :func:`max_with_rows`, then
    gathered, so the gradient goes to the selected neighbour as ``max``'s does."""
    B, M, k, C = x.shape
    x = x.contiguous()
    with torch.no_grad():
        _, rows = max_with_rows(x)
    return x.view(B, M * k, C).gather(1, rows)


class _NormActMax(torch.autograd.Function):
    """max_k act(BN(y)) over neighbours without normalising the full (B, M, k, C) tensor.

    BN is a per-channel affine map a*y + b (a = gamma / sigma) and ReLU is monotone, so
    max_k relu(a y_k + b) = relu(a * max_k y_k + b) for a >= 0 (min_k for a < 0). The batch
    statistics still use every neighbour; only the pooled values are normalised. The
    backward is written out: the statistics' gradient is one affine pass c1 * y + c0 over y,
    plus the pooled gradient scattered to the selected neighbours.
    """

    @staticmethod
    def forward(ctx, y, gamma, beta, mean, invstd, var, relu: bool):
        a = gamma * invstd
        b = beta - mean * a
        y = y.contiguous()
        if bool((a >= 0).all()):
            pooled, arg = max_with_rows(y)
        else:
            hi, arg_hi = max_with_rows(y)
            lo, arg_lo = max_with_rows(-y)
            neg = a < 0
            pooled, arg = torch.where(neg, -lo, hi), torch.where(neg, arg_lo, arg_hi)
        out = torch.addcmul(b, pooled, a)
        if relu:
            out.clamp_min_(0)
        ctx.relu, ctx.stats = relu, var is not None
        ctx.save_for_backward(y, gamma, mean, invstd, pooled, arg, out)
        return out

    @staticmethod
    def backward(ctx, g):
        y, gamma, mean, invstd, pooled, arg, out = ctx.saved_tensors
        if ctx.relu:
            g = g * (out > 0)
        a = gamma * invstd
        dims = tuple(range(g.dim() - 1))
        g_b = g.sum(dims)
        g_a = (g * pooled).sum(dims)
        g_gamma, g_beta = invstd * (g_a - mean * g_b), g_b
        if ctx.stats:  # batch statistics: mean and invstd depend on every element of y
            rows = y.numel() // y.shape[-1]
            g_mean = -g_b * a
            g_var = -0.5 * gamma * (g_a - mean * g_b) * invstd**3
            c1 = 2.0 * g_var / rows
            g_y = torch.addcmul((g_mean / rows - c1 * mean).expand_as(y), y, c1.expand_as(y))
        else:
            g_y = torch.zeros_like(y)
        B, M, k, C = y.shape
        g_y.view(B, M * k, C).scatter_add_(1, arg, g * a)
        return g_y, g_gamma, g_beta, None, None, None, None


def norm_act_max(y: torch.Tensor, norm: nn.BatchNorm1d, act: str | None) -> torch.Tensor:
    """``norm_act(y).max(2)`` for neighbourhoods y (B, M, k, C), computed by :class:`_NormActMax`.

    BatchNorm's running statistics are updated as ``nn.BatchNorm1d`` does in training mode.
    """
    if act not in ("relu", None):
        return max_over_neighbours(norm_act(y, norm, act))
    if norm.training:  # batch statistics, running statistics updated as nn.BatchNorm1d does
        norm.num_batches_tracked.add_(1)
        m = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
        with torch.no_grad():  # ATen's one-pass kernel: ~10x faster than var_mean over rows
            mean, var = torch.batch_norm_update_stats(y.reshape(-1, y.shape[-1]), norm.running_mean,
                                                      norm.running_var, m)
    else:
        mean, var = norm.running_mean, None
    stat_var = var if var is not None else norm.running_var
    invstd = torch.rsqrt(stat_var + norm.eps)
    return _NormActMax.apply(y, norm.weight, norm.bias, mean, invstd, var, act == "relu")


class _GatherShift(torch.autograd.Function):
    """``ops.gather(x, idx) + shift.unsqueeze(2)``: rows of x (B, N, C) at idx (B, M, k), plus a
    per-centre shift (B, M, C), with the shift added in place into the gathered copy (a broadcast
    add into a new (B, M, k, C) tensor costs ~4x as much)."""

    @staticmethod
    def forward(ctx, x, idx, shift):
        B, N, C = x.shape
        rows = ops.batch_rows(idx, N)
        out = x.reshape(B * N, C).index_select(0, rows).view(*idx.shape, C)
        out.add_(shift.unsqueeze(2))
        ctx.save_for_backward(rows)
        ctx.x_shape = x.shape
        return out

    @staticmethod
    def backward(ctx, g):
        (rows,) = ctx.saved_tensors
        B, N, C = ctx.x_shape
        g_x = g_shift = None
        if ctx.needs_input_grad[0]:
            g_x = g.new_zeros(B * N, C).index_add_(0, rows, g.reshape(-1, C)).view(B, N, C)
        if ctx.needs_input_grad[2]:
            g_shift = g.sum(2)
        return g_x, None, g_shift


class Dense(nn.Module):
    """A 1x1 convolution on channel-last features: Linear, optional BatchNorm, activation."""

    def __init__(self, in_ch: int, out_ch: int, bias: bool = False, norm: bool = True, act: str | None = "relu"):
        super().__init__()
        self.linear = nn.Linear(in_ch, out_ch, bias=bias)
        self.norm = nn.BatchNorm1d(out_ch) if norm else None
        self.act = act
        self.in_ch, self.out_ch = in_ch, out_ch

    def post(self, y: torch.Tensor) -> torch.Tensor:
        """Normalisation and activation of an already-computed linear output ``y`` (..., C)."""
        return norm_act(y, self.norm, self.act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.post(self.linear(x))


class MLP(nn.Sequential):
    """A stack of :class:`Dense` layers; ``last_act=False`` leaves the last one linear (+norm)."""

    def __init__(self, in_ch: int, widths: Sequence[int], bias: bool = False, norm: bool = True, act: str | None = "relu",
                 last_act: bool = True):
        layers = []
        for i, w in enumerate(widths):
            layers.append(Dense(in_ch, w, bias=bias, norm=norm, act=act if (last_act or i < len(widths) - 1) else None))
            in_ch = w
        super().__init__(*layers)
        self.out_ch = in_ch


class NeighbourhoodMLP(nn.Module):
    """Shared MLP over neighbourhoods ``[xyz_j - c_i, f_j (nbr_ch), g_i (ctr_ch)]``, pooled over j.

    ``pool="max"`` returns (B, M, C) (PointNet++ set abstraction / FlowNet3D flow
    embedding); ``pool=None`` returns the per-neighbour features (B, M, k, C). With no
    widths the grouped input itself is pooled (FlowNet3D's set up-conv with ``mlp=[]``).
    """

    def __init__(self, nbr_ch: int, widths: Sequence[int], ctr_ch: int = 0, bias: bool = False, norm: bool = True,
                 act: str | None = "relu", last_act: bool = True, pool: str | None = "max", fused: bool | None = None):
        super().__init__()
        self.nbr_ch, self.ctr_ch, self.pool = nbr_ch, ctr_ch, pool
        self.fused = fused_default() if fused is None else bool(fused)  # False: :meth:`textbook`
        self.mlp = MLP(3 + nbr_ch + ctr_ch, widths, bias=bias, norm=norm, act=act, last_act=last_act)
        self.out_ch = self.mlp.out_ch

    def _first_linear(self, first: Dense, xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor,
                      idx: torch.Tensor, centre_feat: torch.Tensor | None) -> torch.Tensor:
        """The first layer's linear map of every neighbourhood, evaluated per point and gathered."""
        w = first.linear.weight
        w_x, w_c = w[:, :3], w[:, 3 + self.nbr_ch:]
        src = xyz if feat is None else torch.cat([xyz, feat], -1)
        per_point = F.linear(src, w[:, : 3 + self.nbr_ch])
        offset = -F.linear(centres, w_x)  # negated on the small tensor: the backward needs no negation
        if centre_feat is not None:
            offset = offset + F.linear(centre_feat, w_c)
        if first.linear.bias is not None:
            offset = offset + first.linear.bias
        return _GatherShift.apply(per_point, idx, offset)

    @staticmethod
    def _grouped(xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, idx: torch.Tensor,
                 centre_feat: torch.Tensor | None) -> torch.Tensor:
        """The grouped input ``[xyz_j - c_i, f_j, g_i]`` (B, M, k, 3 + nbr_ch + ctr_ch)."""
        x = ops.group(xyz, centres, idx, feat)
        if centre_feat is None:
            return x
        return torch.cat([x, centre_feat.unsqueeze(2).expand(-1, -1, idx.shape[-1], -1)], -1)

    def textbook(self, xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, idx: torch.Tensor,
                 centre_feat: torch.Tensor | None = None) -> torch.Tensor:
        """The layer as the published networks compute it: group, concatenate, then per neighbour
        Linear, ``nn.BatchNorm1d`` (over every neighbour of the batch) and activation; max-pool."""
        x = self._grouped(xyz, feat, centres, idx, centre_feat)
        for layer in self.mlp:
            y = layer.linear(x)
            if layer.norm is not None:
                y = layer.norm(y.reshape(-1, y.shape[-1])).view(y.shape)
            if layer.act == "relu":
                y = F.relu(y)
            elif layer.act == "leaky":
                y = F.leaky_relu(y, LEAKY_SLOPE)
            elif layer.act is not None:
                raise ValueError(f"unknown activation '{layer.act}'")
            x = y
        return x.max(2).values if self.pool == "max" else x

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, idx: torch.Tensor,
                centre_feat: torch.Tensor | None = None) -> torch.Tensor:
        if not self.fused:
            return self.textbook(xyz, feat, centres, idx, centre_feat)
        layers = list(self.mlp)
        if not layers:
            x = self._grouped(xyz, feat, centres, idx, centre_feat)
        for i, layer in enumerate(layers):
            y = self._first_linear(layer, xyz, feat, centres, idx, centre_feat) if i == 0 else layer.linear(x)
            if i == len(layers) - 1 and self.pool == "max" and layer.norm is not None:
                return norm_act_max(y, layer.norm, layer.act)  # the last layer fuses BN + act + max-pool
            x = layer.post(y)
        return max_over_neighbours(x) if self.pool == "max" else x


def use_fused_kernels(model: nn.Module, fused: bool = True) -> nn.Module:
    """Switch every :class:`NeighbourhoodMLP` of ``model`` to the fused kernels or to the textbook
    path (``fused=False``: the published network's computation and FLOPs). The function and the
    parameters are the same; only the work differs."""
    for m in model.modules():
        if isinstance(m, NeighbourhoodMLP):
            m.fused = bool(fused)
    return model


def level_sizes(n: int, spec: Sequence[int | float]) -> list[int]:
    """Points per sampling level: ints are published counts, floats fractions of ``n``; nested, >= 1."""
    sizes, prev = [], n
    for s in spec:
        m = int(s) if isinstance(s, int) else int(round(n * float(s)))
        prev = max(1, min(prev, m))
        sizes.append(prev)
    return sizes


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction on given centres: group ``k`` neighbours, shared MLP, max-pool.

    ``radius=None`` groups by kNN (FlowStep3D); a radius uses the ball query (FlowNet3D).
    Centres are usually a prefix of one sampling order (see :func:`fedrsu.sceneflow.ops.sample_order`).
    """

    def __init__(self, k: int, in_ch: int, widths: Sequence[int], radius: float | None = None, norm: bool = True,
                 act: str | None = "relu"):
        super().__init__()
        self.k, self.radius = k, radius
        self.mlp = NeighbourhoodMLP(in_ch, widths, norm=norm, act=act)
        self.out_ch = self.mlp.out_ch

    def neighbours(self, centres: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        k = min(self.k, xyz.shape[1])
        if self.radius is None:
            return ops.knn(centres, xyz, k)
        return ops.ball_query(centres, xyz, self.radius, self.k)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, idx: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Features (B, M, C) at ``centres`` (B, M, 3) pooled from ``xyz``/``feat`` (B, N, *)."""
        if idx is None:
            idx = self.neighbours(centres, xyz)
        return self.mlp(xyz, feat, centres, idx)


class FlowEmbedding(nn.Module):
    """FlowNet3D flow embedding: kNN of each pc1 point in pc2, MLP on ``[p2_j - p1_i, f2_j, f1_i]``, max.

    With ``radius`` set, neighbours farther than it are replaced by the nearest one
    (FlowStep3D's local correlation, ``loc_flow_rad``).
    """

    def __init__(self, k: int, ch: int, widths: Sequence[int], radius: float | None = None):
        super().__init__()
        self.k, self.radius = k, radius
        self.mlp = NeighbourhoodMLP(ch, widths, ctr_ch=ch)
        self.out_ch = self.mlp.out_ch

    def forward(self, xyz1: torch.Tensor, feat1: torch.Tensor, xyz2: torch.Tensor, feat2: torch.Tensor) -> torch.Tensor:
        idx = ops.knn(xyz1, xyz2, min(self.k, xyz2.shape[1]))
        if self.radius is not None:
            d = (ops.gather(xyz2, idx) - xyz1.unsqueeze(2)).norm(dim=-1)
            idx = torch.where(d > self.radius, idx[..., :1], idx)
        return self.mlp(xyz2, feat2, xyz1, idx, centre_feat=feat1)


class FeaturePropagation(nn.Module):
    """PointNet++ feature propagation: 3-NN inverse-distance interpolation, concat skip, MLP."""

    def __init__(self, in_ch: int, skip_ch: int, widths: Sequence[int], bias: bool = True):
        super().__init__()
        self.mlp = MLP(in_ch + skip_ch, widths, bias=bias)
        self.out_ch = self.mlp.out_ch

    def forward(self, fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, coarse_feat: torch.Tensor,
                skip: torch.Tensor | None = None) -> torch.Tensor:
        x = ops.three_nn_interpolate(fine_xyz, coarse_xyz, coarse_feat)
        if skip is not None:
            x = torch.cat([x, skip], -1)
        return self.mlp(x)


def scaled(widths: Sequence[int], width: float, minimum: int = 4) -> list[int]:
    """Channel widths multiplied by ``width`` (tiny presets), at least ``minimum``."""
    return [max(minimum, int(round(w * width))) for w in widths]
