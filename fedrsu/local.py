"""THE local-training loop: every algorithm's client work runs through ``train_local``.

Algorithms change its behaviour only through client hooks (extra loss terms, gradient
corrections, post-step updates) and the phase settings (which parameters train, how long).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from fedrsu.algorithm import ClientContext, ClientHook
from fedrsu.config import LossConfig, TrainConfig
from fedrsu.data.batching import iterate_batches
from fedrsu.data.pairs import ScenePair
from fedrsu.losses import self_supervised_loss


class LocalTrainingError(RuntimeError):
    """Local training hit a non-finite loss or another unrecoverable problem."""


class Cancelled(Exception):
    """The caller asked the loop to stop (e.g. a Ray deadline cancelled the task)."""


@dataclass
class LocalResult:
    steps: int
    samples: int  # samples seen (with repetition over epochs)
    loss: float  # mean training loss over steps
    chamfer: float
    smoothness: float


def make_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)


def select_trainable(model: torch.nn.Module, which: str) -> list[torch.nn.Parameter]:
    """Parameters trained in a phase: all, only the backbone's declared head, or the body."""
    prefixes = tuple(getattr(model, "head_prefixes", ()))
    if which != "all" and not prefixes:
        raise ValueError(f"{type(model).__name__} declares no head_prefixes; cannot train '{which}' only")
    chosen = []
    for name, p in model.named_parameters():
        in_head = name.startswith(prefixes) if prefixes else False
        keep = which == "all" or (which == "head") == in_head
        p.requires_grad_(keep)
        if keep:
            chosen.append(p)
    return chosen


def train_local(
    model: torch.nn.Module,
    pairs: list[ScenePair],
    *,
    ctx: ClientContext,
    hooks: tuple[ClientHook, ...],
    train_cfg: TrainConfig,
    loss_cfg: LossConfig,
    n_points: int,
    rng: np.random.Generator,
    epochs: float,
    trainable: str = "all",
    max_steps: int | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> LocalResult:
    """Run ``epochs`` passes (fractional allowed) of self-supervised training on ``pairs``."""
    if not pairs:
        raise LocalTrainingError(f"client '{ctx.client_id}' has no training pairs")
    params = select_trainable(model, trainable)
    opt = make_optimizer(params, train_cfg)
    ctx.lr = train_cfg.lr
    batches_per_epoch = math.ceil(len(pairs) / train_cfg.batch_size)
    limit = max(1, int(round(epochs * batches_per_epoch)))
    caps = [c for c in (max_steps, train_cfg.max_local_steps) if c is not None]
    if caps:
        limit = min(limit, *caps)
    model.train()
    losses, chs, regs = [], [], []
    samples = 0
    try:
        while len(losses) < limit:
            for batch in iterate_batches(pairs, train_cfg.batch_size, n_points, rng):
                if should_stop is not None and should_stop():
                    raise Cancelled(f"client '{ctx.client_id}' stopped after {len(losses)} steps")
                flows = model(batch.pc1, batch.pc2)
                loss, parts = self_supervised_loss(batch.pc1, batch.pc2, flows, loss_cfg, batch.static_prob)
                for hook in hooks:
                    extra = hook.extra_loss(ctx, model)
                    if extra is not None:
                        loss = loss + extra
                if not torch.isfinite(loss):
                    raise LocalTrainingError(
                        f"client '{ctx.client_id}' round {ctx.round}: non-finite loss {float(loss)} at step {len(losses)}"
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                for hook in hooks:
                    hook.on_before_optimizer_step(ctx, model)
                if train_cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(params, train_cfg.grad_clip)
                opt.step()
                for hook in hooks:
                    hook.on_after_optimizer_step(ctx, model)
                losses.append(float(loss.detach()))
                chs.append(parts["chamfer"])
                regs.append(parts["smoothness"])
                samples += batch.size
                ctx.steps += 1
                if len(losses) >= limit:
                    break
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return LocalResult(steps=len(losses), samples=samples, loss=float(np.mean(losses)),
                       chamfer=float(np.mean(chs)), smoothness=float(np.mean(regs)))
