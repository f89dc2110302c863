"""The run's model: the configured backbone and the global model's initial weights."""
from __future__ import annotations

import torch

from fedrsu import params as P
from fedrsu.backbones import build_backbone
from fedrsu.config import ExperimentConfig
from fedrsu.seeding import stable_seed


def build_model(cfg: ExperimentConfig) -> torch.nn.Module:
    return build_backbone(cfg.model.backbone, cfg.model.preset, **cfg.model.options)


def initial_params(cfg: ExperimentConfig) -> P.Params:
    """The global model's initial weights: a function of the experiment seed only."""
    torch.manual_seed(stable_seed("init", cfg.seed) % (2**63))
    return P.get_params(build_model(cfg))
