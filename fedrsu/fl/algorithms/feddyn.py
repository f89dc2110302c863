"""FedDyn: Acar et al., "Federated Learning Based on Dynamic Regularization", ICLR 2021
(Algorithm 1).

Client k minimises  L_k(w) - <g_k, w> + (alpha/2)||w - w^{t-1}||^2  and then updates its
linear term  g_k = g_k - alpha (w_k - w^{t-1})  (g_k is checkpointed with the client).
Server: h = h - (alpha/N) sum_{k in P} (w_k - w^{t-1});  w^t = mean_{k in P} w_k - h/alpha
(uniform mean over the participants). Only trainable parameters are regularised and
corrected; BatchNorm buffers are averaged. alpha = 0.01 (FedRSU reference config)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import (Algorithm, ClientContext, ClientHook, ClientPhase, HParam, ServerContext, ServerHook,
                              model_device, register_algorithm, sq_distance, trainable_params, uniform_mean)

G, H = "feddyn_g", "feddyn_h"


@dataclass(frozen=True)
class DynamicRegularizer(ClientHook):
    alpha: float
    name = "feddyn"

    def on_round_start(self, ctx: ClientContext) -> None:
        g = ctx.state.get(G, {})
        ctx.scratch[G] = ctx.tensors(g)

    def extra_loss(self, ctx: ClientContext, model: torch.nn.Module) -> torch.Tensor:
        g = ctx.scratch[G]
        linear = [(p * g[k]).sum() for k, p in trainable_params(model) if k in g]
        lin = torch.stack(linear).sum() if linear else torch.zeros((), device=model_device(model))
        return 0.5 * self.alpha * sq_distance(model, ctx.anchor()) - lin

    def on_round_end(self, ctx: ClientContext) -> None:
        keys = [k for k, _ in trainable_params(ctx.model)]
        w = P.get_params(ctx.model, keys)
        g = ctx.state.get(G, {})
        ctx.state[G] = {k: (g.get(k, 0.0) - self.alpha * (w[k] - ctx.global_params[k])).astype(np.float32) for k in keys}


@dataclass(frozen=True)
class DynamicServerState(ServerHook):
    alpha: float
    name = "feddyn"

    def after_aggregate(self, ctx: ServerContext) -> None:
        ups = [u for u in ctx.updates if u.params is not None]
        keys = [k for k in ctx.trainable if k in ctx.old_params]
        h = ctx.state.get(H) or {k: np.zeros_like(ctx.old_params[k]) for k in keys}
        drift = {k: sum(np.asarray(u.params[k], np.float64) - ctx.old_params[k] for u in ups) for k in keys}
        h = {k: (h[k] - self.alpha / ctx.population * drift[k]).astype(np.float32) for k in keys}
        ctx.state[H] = h
        for k in keys:
            ctx.new_params[k] = (ctx.new_params[k] - h[k] / self.alpha).astype(ctx.old_params[k].dtype)


@register_algorithm("feddyn", paper="Acar et al., ICLR 2021", kind="gfl",
                    display="FedDyn", order=110, summary="linear + quadratic local term; server state h", hparams=(
    HParam("alpha", 0.01, "dynamic regularisation weight alpha", "(0, 1000]"),
))
def feddyn(alpha: float) -> Algorithm:
    if alpha <= 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    return Algorithm(name="feddyn", phases=(ClientPhase(hooks=(DynamicRegularizer(alpha),)),), aggregate=uniform_mean,
                     server_hooks=(DynamicServerState(alpha),))
