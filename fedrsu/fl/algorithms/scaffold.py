"""SCAFFOLD: Karimireddy et al., "SCAFFOLD: Stochastic Controlled Averaging for Federated
Learning", ICML 2020 (Algorithm 1, option II).

Client: every gradient is corrected by (c - c_i) before the optimizer step; after K steps
with learning rate eta, c_i+ = c_i - c + (x - y) / (K eta) and dc_i = c_i+ - c_i is uploaded.
Server: x = x + lr * mean(y - x) (uniform mean, as in the paper) and
c = c + (|S| / N) mean(dc_i). c_i stays on the client (checkpointed), c is broadcast.

With Adam (the FedRSU default) the corrected gradient goes through Adam; the reference
instead shifts the weights by lr (c - c_i) after each step and counts K in mini-batches
(docs/ALGORITHMS.md). BatchNorm buffers are averaged, never corrected."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import (Algorithm, ClientContext, ClientHook, ClientPhase, HParam, ServerContext, ServerHook, ServerOptSpec,
                              register_algorithm, trainable_params, uniform_mean)

C, CI, DC = "scaffold_c", "scaffold_ci", "scaffold_dc"


@dataclass(frozen=True)
class ControlVariateCorrection(ClientHook):
    name = "scaffold"

    def on_round_start(self, ctx: ClientContext) -> None:
        c, ci = ctx.broadcast.get(C, {}), ctx.state.get(CI, {})
        ctx.scratch[DC] = ctx.tensors({k: np.asarray(c.get(k, 0.0), np.float32) - np.asarray(ci.get(k, 0.0), np.float32)
                                       for k, _ in trainable_params(ctx.model)})

    def on_before_optimizer_step(self, ctx: ClientContext, model: torch.nn.Module) -> None:
        corr = ctx.scratch[DC]
        for k, p in model.named_parameters():
            if p.grad is not None:
                p.grad.add_(corr[k])

    def on_round_end(self, ctx: ClientContext) -> None:
        c, ci = ctx.broadcast.get(C, {}), ctx.state.get(CI, {})
        y = P.get_params(ctx.model, [k for k, _ in trainable_params(ctx.model)])
        scale = 1.0 / (max(ctx.steps, 1) * ctx.lr)
        new = {k: (ci.get(k, 0.0) - c.get(k, 0.0) + (ctx.global_params[k] - y[k]) * scale).astype(np.float32) for k in y}
        ctx.extras[DC] = {k: new[k] - ci.get(k, 0.0) for k in new}
        ctx.state[CI] = new


@dataclass(frozen=True)
class ServerControlVariate(ServerHook):
    name = "scaffold"

    def after_aggregate(self, ctx: ServerContext) -> None:
        dcs = [u.extras[DC] for u in ctx.updates if DC in u.extras]
        if not dcs:
            return
        c = ctx.broadcast.get(C) or P.zeros_like(dcs[0])
        total = P.weighted_average(dcs, [1.0] * len(dcs))
        ctx.broadcast[C] = P.add(c, total, len(dcs) / ctx.population)


@register_algorithm("scaffold", paper="Karimireddy et al., ICML 2020", kind="gfl",
                    display="SCAFFOLD", order=60, summary="gradient `+ c - c_i`; control variates (option II)",
                    hparams=(
    HParam("server_lr", 1.0, "global step size eta_g on the averaged update", "(0, 100]"),
))
def scaffold(server_lr: float) -> Algorithm:
    return Algorithm(name="scaffold", phases=(ClientPhase(hooks=(ControlVariateCorrection(),)),), aggregate=uniform_mean,
                     server_opt=ServerOptSpec("sgd", lr=server_lr), server_hooks=(ServerControlVariate(),))
