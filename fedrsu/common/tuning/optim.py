"""The local optimizers: Adam and SGD with ``torch.optim``'s update rules, without ``torch.optim``.

Why not ``torch.optim`` itself: every ``Optimizer.step`` and ``zero_grad`` of torch 2.13 imports
``torch._dynamo`` (the compiler stack), which costs about 1-1.5 s of CPU and ~60 MiB of private
memory in each process that trains. With one Ray actor per RSU client that is paid 21 times per
run and is the largest avoidable share of a client actor's memory (``bench/runtime.py``).

The rules are torch's CPU defaults (single-tensor path, no AMSGrad, no Nesterov, no dampening,
not maximising), applied with the same operations in the same order:

- Adam (Kingma & Ba, ICLR 2015; the paper's local optimizer): ``g += wd * p``,
  ``m = lerp(m, g, 1 - b1)``, ``v = b2 v + (1 - b2) g^2``,
  ``p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)``;
- SGD with momentum: ``g += wd * p``; ``buf = g`` on the first step, else ``buf = mu buf + g``;
  ``p -= lr * buf``.

Parameters without a gradient are skipped and keep their state, as in torch.
``tests/test_optim.py`` checks the trajectories against ``torch.optim`` step by step. The server
optimizers (:mod:`fedrsu.fl.server_opt`) run once per round in one process and stay on ``torch.optim``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class LocalOptimizer:
    """Shared parts: the parameter list, ``zero_grad`` and per-parameter state."""

    params: list[torch.nn.Parameter]
    lr: float
    weight_decay: float = 0.0
    state: dict[int, dict[str, torch.Tensor | int]] = field(default_factory=dict)

    @property
    def param_groups(self) -> list[dict[str, list[torch.nn.Parameter]]]:
        """One group of all parameters, as ``torch.amp.GradScaler`` expects of an optimizer."""
        return [{"params": self.params}]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.detach_().zero_()

    def _gradients(self) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """(index, parameter data, gradient with L2 weight decay) of every parameter with a gradient."""
        out = []
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            g = p.grad if self.weight_decay == 0 else p.grad.add(p.detach(), alpha=self.weight_decay)
            out.append((i, p.detach(), g))
        return out


@dataclass
class Adam(LocalOptimizer):
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8

    @torch.no_grad()
    def step(self) -> None:
        b1, b2 = self.betas
        for i, p, g in self._gradients():
            st = self.state.get(i)
            if st is None:  # first step of this parameter: zero moments
                st = self.state[i] = {"step": 0, "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
            st["step"] += 1
            t = st["step"]
            st["exp_avg"].lerp_(g, 1 - b1)
            st["exp_avg_sq"].mul_(b2).addcmul_(g, g, value=1 - b2)
            step_size = self.lr / (1 - b1**t)
            denom = (st["exp_avg_sq"].sqrt() / (1 - b2**t) ** 0.5).add_(self.eps)
            p.addcdiv_(st["exp_avg"], denom, value=-step_size)


@dataclass
class SGD(LocalOptimizer):
    momentum: float = 0.0

    @torch.no_grad()
    def step(self) -> None:
        for i, p, g in self._gradients():
            if self.momentum != 0:
                st = self.state.get(i)
                if st is None:
                    st = self.state[i] = {"momentum_buffer": torch.clone(g).detach()}
                else:
                    st["momentum_buffer"].mul_(self.momentum).add_(g)
                g = st["momentum_buffer"]
            p.add_(g, alpha=-self.lr)
