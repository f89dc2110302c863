"""Parameter-free scene-flow baselines with the backbone forward contract.

- :class:`ZeroFlow`: f = 0. For a static roadside sensor this is the "everything is
  static" answer; its epe3d is the mean true motion, the bar every learnt model must clear.
- :class:`NearestNeighbourFlow`: f_a = nn_{pc2}(p_a) - p_a, the flow that minimises the
  one-directional Chamfer term of Eq. (1) point by point (no smoothness).

``model(pc1, pc2)`` returns ``[flow]`` with flow (B, N, 3), like every backbone.
"""
from __future__ import annotations

import torch
from torch import nn

from fedrsu.sceneflow import ops


class ZeroFlow(nn.Module):
    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        return [torch.zeros_like(pc1)]


class NearestNeighbourFlow(nn.Module):
    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> list[torch.Tensor]:
        idx = ops.knn(pc1, pc2, 1)[..., 0]
        return [ops.gather(pc2, idx) - pc1]


BASELINES: dict[str, type[nn.Module]] = {"zero": ZeroFlow, "nearest_neighbour": NearestNeighbourFlow}


def build_baseline(name: str) -> nn.Module:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline '{name}'; known: {', '.join(BASELINES)}")
    return BASELINES[name]()
