"""The run's model: the configured backbone and the global model's initial weights."""
from __future__ import annotations

import torch

from fedrsu.common import params as P
from fedrsu.sceneflow.backbones import build_backbone
from fedrsu.config import ExperimentConfig
from fedrsu.common.seeding import stable_seed


def build_model(cfg: ExperimentConfig) -> torch.nn.Module:
    return build_backbone(cfg.model.backbone, cfg.model.preset, **cfg.model.options)


def initial_params(cfg: ExperimentConfig) -> P.Params:
    """The global model's initial weights: a function of the experiment seed only."""
    torch.manual_seed(stable_seed("init", cfg.seed) % (2**63))
    return P.get_params(build_model(cfg))


def initial_model(cfg: ExperimentConfig) -> tuple[P.Params, set[str]]:
    """The global model's initial weights and the names of its trainable ones (``Experiment``'s ``initial_model``)."""
    params = initial_params(cfg)
    return params, set(P.trainable_keys(build_model(cfg)))
