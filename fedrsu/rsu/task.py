"""The RSU's local task: self-supervised scene flow on its training pairs (paper Sec. III-B).

The loss is Chamfer + smoothness (paper Eq. (1)-(3)), with Chamfer weighted by the
per-point static probability from camera optical flow for multi-modal clients (Eq. (4)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from fedrsu.config import LossConfig
from fedrsu.data.pairs import ScenePair
from fedrsu.data.training.batching import iterate_batches
from fedrsu.sceneflow.losses import self_supervised_loss


@dataclass
class SceneFlowTask:
    """A :class:`fedrsu.fl.local.LocalTask` over a client's training pairs (a list, or a sequence
    that decodes each pair when indexed: a population client's memory-mapped shard)."""

    pairs: Sequence[ScenePair]
    n_points: int
    loss_cfg: LossConfig
    device: torch.device = torch.device("cpu")  # where batches go (the model's device)

    @property
    def num_samples(self) -> int:
        return len(self.pairs)

    def batches_per_epoch(self, batch_size: int) -> int:
        return math.ceil(len(self.pairs) / batch_size)

    def epoch(self, batch_size: int, rng: np.random.Generator) -> Iterator[Any]:
        return (b.to(self.device) for b in iterate_batches(self.pairs, batch_size, self.n_points, rng))

    def loss(self, model: torch.nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        """The self-supervised loss of ``model``'s flows; under a mixed-precision autocast the
        forward pass runs in half precision and the loss in float32."""
        flows = model(batch.pc1, batch.pc2)
        with torch.autocast(device_type=batch.pc1.device.type, enabled=False):
            flows = [f.float() for f in flows]
            return self_supervised_loss(batch.pc1, batch.pc2, flows, self.loss_cfg, batch.static_prob)
