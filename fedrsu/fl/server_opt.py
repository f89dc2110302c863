"""Server optimizer: the averaged client update is a pseudo-gradient for a torch optimizer.

Reddi et al., "Adaptive Federated Optimization", ICLR 2021: with g = w - avg(w_k), SGD
with lr 1 is FedAvg, SGD with momentum is FedAvgM (Hsu et al. 2019: v = beta v + g,
w = w - lr v, exactly torch SGD's heavy ball), Adam is FedAdam, and Adagrad/Yogi are
FedAdagrad/FedYogi. Only trainable parameters are optimized; buffers (BatchNorm running
statistics) take the averaged value directly.

FedAdam uses ``torch.optim.Adam`` (with bias correction, eps = tau); Reddi et al.'s
Algorithm 2 has no bias correction (see docs/ALGORITHMS.md). FedAdagrad and FedYogi follow
Algorithm 2: a first moment with beta1, v initialised to tau^2, no bias correction.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import ServerOptSpec


class AdaptiveFedOpt(torch.optim.Optimizer):
    """FedAdagrad / FedYogi of Reddi et al. (ICLR 2021), Algorithm 2, on the pseudo-gradient.

    m = b1 m + (1 - b1) g;  v = v + g^2 (adagrad)  or  v = v - (1 - b2) g^2 sign(v - g^2) (yogi,
    Zaheer et al., NeurIPS 2018);  w = w - lr m / (sqrt(v) + tau);  v starts at tau^2.
    """

    def __init__(self, params, rule: str, lr: float, betas: tuple[float, float], tau: float):
        if rule not in ("adagrad", "yogi"):
            raise ValueError(f"unknown adaptive rule '{rule}'")
        super().__init__(params, dict(lr=lr, betas=betas, tau=tau, rule=rule))

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            b1, b2 = group["betas"]
            tau = group["tau"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state[p]
                if not st:
                    st["m"] = torch.zeros_like(p)
                    st["v"] = torch.full_like(p, tau * tau)
                g = p.grad
                st["m"].mul_(b1).add_(g, alpha=1 - b1)
                g2 = g * g
                if group["rule"] == "adagrad":
                    st["v"].add_(g2)
                else:
                    st["v"].sub_((1 - b2) * g2 * torch.sign(st["v"] - g2))
                p.sub_(group["lr"] * st["m"] / (st["v"].sqrt() + tau))


def make_server_optimizer(spec: ServerOptSpec, tensors: list[torch.Tensor]) -> torch.optim.Optimizer:
    if spec.name == "sgd":
        return torch.optim.SGD(tensors, lr=spec.lr, momentum=spec.momentum)
    if spec.name == "adam":
        return torch.optim.Adam(tensors, lr=spec.lr, betas=spec.betas, eps=spec.tau)
    return AdaptiveFedOpt(tensors, spec.name, lr=spec.lr, betas=spec.betas, tau=spec.tau)


class ServerOptimizer:
    def __init__(self, spec: ServerOptSpec, params: P.Params, trainable: set[str]):
        self.spec = spec
        self.keys = [k for k in params if k in trainable and P.is_float(params[k])]
        self._tensors = {k: torch.zeros(params[k].shape, dtype=torch.float32) for k in self.keys}
        self._opt = None if spec.is_plain_average else make_server_optimizer(spec, list(self._tensors.values()))

    def step(self, params: P.Params, aggregated: P.Params) -> P.Params:
        """New global weights from the old ones and the aggregate of the uploads.

        Keys missing from ``aggregated`` (a personal head nobody uploads) keep their value.
        """
        new = {k: np.array(v) for k, v in params.items()}
        for k, v in aggregated.items():
            if k not in self._tensors:
                new[k] = np.array(v)  # buffers and keys outside the optimizer
        if self._opt is None:
            for k in self.keys:
                if k in aggregated:
                    new[k] = np.array(aggregated[k])
            return new
        self._opt.zero_grad(set_to_none=True)
        for k, t in self._tensors.items():
            t.data.copy_(torch.from_numpy(np.asarray(params[k], dtype=np.float32)))
            if k in aggregated:
                t.grad = torch.from_numpy(np.asarray(params[k], np.float32) - np.asarray(aggregated[k], np.float32))
        self._opt.step()
        for k, t in self._tensors.items():
            new[k] = t.detach().numpy().copy()
        return new

    def state_dict(self) -> dict[str, Any]:
        return {} if self._opt is None else self._opt.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self._opt is not None and state:
            self._opt.load_state_dict(state)
