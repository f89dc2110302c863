"""pFedMe: Dinh, Tran and Nguyen, "Personalized Federated Learning with Moreau Envelopes",
NeurIPS 2020 (Algorithm 1).

Per mini-batch the personalised model theta approximately solves
min_theta f_i(theta) + (lam/2)||theta - w_i||^2 with ``inner_steps`` optimizer steps (K), then
the local model moves  w_i = w_i - eta * lam * (w_i - theta). theta starts each round from the
received global model; the client uploads w_i and keeps theta as its personal model
(checkpointed, used for personalised evaluation). Server: w = (1 - beta) w + beta mean(w_i),
i.e. SGD with lr beta on the pseudo-gradient.

Defaults from the FedRSU reference (``9.4_per``): lam 1, eta 0.01, beta 0.5, K = 1 (the
reference has no inner loop; the paper uses K = 5)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import (Algorithm, ClientContext, ClientHook, ClientPhase, HParam, ServerOptSpec, register_algorithm,
                              sq_distance, trainable_params)

LOCAL = "pfedme_local"


@dataclass(frozen=True)
class MoreauEnvelope(ClientHook):
    lam: float
    eta: float
    name = "pfedme"

    def on_round_start(self, ctx: ClientContext) -> None:
        ctx.scratch[LOCAL] = {k: v.clone() for k, v in ctx.anchor().items()}

    def extra_loss(self, ctx: ClientContext, model: torch.nn.Module) -> torch.Tensor:
        return 0.5 * self.lam * sq_distance(model, ctx.scratch[LOCAL])

    def on_batch_end(self, ctx: ClientContext, model: torch.nn.Module) -> None:
        w = ctx.scratch[LOCAL]
        with torch.no_grad():
            for k, theta in trainable_params(model):
                w[k] -= self.eta * self.lam * (w[k] - theta)

    def on_round_end(self, ctx: ClientContext) -> None:
        theta = P.get_params(ctx.model)
        ctx.state["personal"] = theta
        ctx.upload = {**theta, **{k: v.detach().cpu().numpy().copy() for k, v in ctx.scratch[LOCAL].items()}}


@register_algorithm("pfedme", paper="Dinh et al., NeurIPS 2020", kind="pfl",
                    display="pFedMe", order=170, summary="Moreau-envelope personal model, K inner steps", hparams=(
    HParam("lam", 1.0, "Moreau-envelope weight lambda", "(0, 1000]"),
    HParam("eta", 0.01, "step of the local model towards the personalised model", "(0, 100]"),
    HParam("beta", 0.5, "server mixing: w = (1 - beta) w + beta mean(w_i)", "(0, 1]"),
    HParam("inner_steps", 1, "optimizer steps K on each mini-batch for the personalised model", "[1, 1000]"),
))
def pfedme(lam: float, eta: float, beta: float, inner_steps: int) -> Algorithm:
    if lam <= 0 or eta <= 0:
        raise ValueError(f"lam and eta must be > 0, got lam={lam}, eta={eta}")
    if not 0 < beta <= 1:
        raise ValueError(f"beta must be in (0, 1], got {beta}")
    return Algorithm(name="pfedme", phases=(ClientPhase(hooks=(MoreauEnvelope(lam, eta),), inner_steps=inner_steps),),
                     server_opt=ServerOptSpec("sgd", lr=beta), eval_model="personal")
