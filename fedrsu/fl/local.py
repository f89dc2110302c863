"""THE local-training loop: every algorithm's client work runs through ``train_local``.

Algorithms change its behaviour only through client hooks (extra loss terms, gradient
corrections, post-step updates) and the phase settings (which parameters train, how long,
how many optimizer steps per mini-batch). What is trained on is a ``LocalTask``: the
self-supervised scene-flow objective (paper Eq. (1)-(3), :mod:`fedrsu.rsu.task`) for RSU
clients, or any other differentiable objective (e.g. the quadratic problems of
:mod:`fedrsu.fl.quadratic`). The loop knows no task: a task's ``loss`` returns the loss and
its named parts, which travel up as ``ClientUpdate.loss_parts``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping, Protocol

import numpy as np
import torch

from fedrsu.fl.algorithm import ClientContext, ClientHook, model_device
from fedrsu.config import TrainConfig
from fedrsu.common.precision import LossScaler, autocast
from fedrsu.common.tuning.optim import SGD, Adam, LocalOptimizer


class LocalTrainingError(RuntimeError):
    """Local training hit a non-finite loss or another unrecoverable problem."""


class Cancelled(Exception):
    """The caller asked the loop to stop (e.g. a Ray deadline cancelled the task)."""


class LocalTask(Protocol):
    """What a client trains on: batches of one epoch and the loss of a model on a batch."""

    num_samples: int

    def batches_per_epoch(self, batch_size: int) -> int: ...

    def epoch(self, batch_size: int, rng: np.random.Generator) -> Iterator[Any]: ...

    def loss(self, model: torch.nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]: ...


@dataclass
class LocalResult:
    steps: int  # mini-batches processed (each with ``inner_steps`` optimizer steps)
    samples: int  # samples seen (with repetition over epochs)
    loss: float  # mean training loss over steps
    parts: dict[str, float] = field(default_factory=dict)  # mean of each loss part


def make_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig, device: torch.device | None = None) -> Any:
    """A fresh local optimizer per phase with ``torch.optim``'s rules.

    On a GPU it is ``torch.optim`` itself with its fused (Adam) or foreach (SGD) kernels: one
    launch for all parameters instead of several per tensor. On the CPU it is the equivalent
    :mod:`fedrsu.common.tuning.optim` (which says why not ``torch.optim`` there); ``tests/test_optim.py``
    checks both against the reference trajectories.
    """
    if device is not None and device.type == "cuda":
        return torch_optimizer(params, cfg)
    if cfg.optimizer == "adam":
        return Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)


def torch_optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    """``torch.optim``'s Adam (fused) or SGD (foreach) with the local optimizer's settings."""
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay, foreach=True)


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


def planned_steps(batches_per_epoch: int, epochs: float, train_cfg: TrainConfig, max_steps: int | None = None) -> int:
    """Mini-batches one phase runs: ``epochs`` passes (fractional allowed), capped."""
    limit = max(1, int(round(epochs * batches_per_epoch)))
    caps = [c for c in (max_steps, train_cfg.max_local_steps) if c is not None]
    return min(limit, *caps) if caps else limit


@dataclass
class _Stepper:
    """What one optimizer step of :func:`train_local` needs besides the batch."""

    model: torch.nn.Module
    task: LocalTask
    ctx: ClientContext
    hooks: tuple[ClientHook, ...]
    params: list[torch.nn.Parameter]
    opt: LocalOptimizer | torch.optim.Optimizer
    scaler: LossScaler
    train_cfg: TrainConfig
    device: torch.device

    def step(self, batch: Any, done: int) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """Forward (under the configured autocast), the hooks' extra loss, backward, the hooks around the
        optimizer step, clipping; ``done``: the mini-batches before this one (for the error message)."""
        ctx, hooks, model = self.ctx, self.hooks, self.model
        with autocast(self.device, self.train_cfg.precision):
            loss, parts = self.task.loss(model, batch)
        for hook in hooks:
            extra = hook.extra_loss(ctx, model)
            if extra is not None:
                loss = loss + extra
        if not torch.isfinite(loss):
            raise LocalTrainingError(f"client '{ctx.client_id}' round {ctx.round}: non-finite loss {float(loss)} at step {done}")
        self.opt.zero_grad(set_to_none=True)
        self.scaler.backward(loss)
        self.scaler.unscale(self.opt)  # hooks and clipping see the true gradients
        for hook in hooks:
            hook.on_before_optimizer_step(ctx, model)
        if self.train_cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.params, self.train_cfg.grad_clip)
        self.scaler.step(self.opt)
        for hook in hooks:
            hook.on_after_optimizer_step(ctx, model)
        ctx.steps += 1
        return loss, parts


def train_local(
    model: torch.nn.Module,
    task: LocalTask,
    *,
    ctx: ClientContext,
    hooks: tuple[ClientHook, ...],
    train_cfg: TrainConfig,
    rng: np.random.Generator,
    epochs: float,
    trainable: str = "all",
    inner_steps: int = 1,
    max_steps: int | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> LocalResult:
    """Run ``epochs`` passes of ``task`` on ``model``, calling ``hooks`` at every hook point.

    The loop runs where ``model`` is (its parameters' device); the task's batches must be there
    too. ``train_cfg.precision`` sets the forward pass's autocast (:mod:`fedrsu.common.precision`).
    """
    if task.num_samples == 0:
        raise LocalTrainingError(f"client '{ctx.client_id}' has no training samples")
    params = select_trainable(model, trainable)
    device = model_device(model)
    stepper = _Stepper(model, task, ctx, hooks, params, make_optimizer(params, train_cfg, device),
                       LossScaler(device, train_cfg.precision), train_cfg, device)
    ctx.lr, ctx.optimizer, ctx.momentum = train_cfg.lr, train_cfg.optimizer, train_cfg.momentum
    limit = planned_steps(task.batches_per_epoch(train_cfg.batch_size), epochs, train_cfg, max_steps)
    model.train()
    losses: list[float] = []
    parts_acc: dict[str, list[float]] = {}
    samples = 0
    try:
        while len(losses) < limit:
            for batch in task.epoch(train_cfg.batch_size, rng):
                if should_stop is not None and should_stop():
                    raise Cancelled(f"client '{ctx.client_id}' stopped after {len(losses)} steps")
                for _ in range(inner_steps):
                    loss, parts = stepper.step(batch, len(losses))
                for hook in hooks:
                    hook.on_batch_end(ctx, model)
                losses.append(float(loss.detach()))
                for k, v in parts.items():
                    parts_acc.setdefault(k, []).append(float(v))
                samples += getattr(batch, "size", 1)
                if len(losses) >= limit:
                    break
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
    return LocalResult(steps=len(losses), samples=samples, loss=float(np.mean(losses)),
                       parts={k: float(np.mean(v)) for k, v in parts_acc.items()})
