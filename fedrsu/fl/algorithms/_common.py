"""Hooks shared by several algorithms (not an algorithm: the leading underscore keeps it
out of the registry)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import ClientContext, ClientHook, head_keys, sq_distance


@dataclass(frozen=True)
class ProximalTerm(ClientHook):
    """(mu / 2) ||theta - anchor||^2 added to every mini-batch loss.

    FedProx's local objective (Li et al., MLSys 2020, Eq. (2)) with the round's received
    weights as anchor; Ditto's personal objective (Li et al., ICML 2021, Eq. (2)) likewise.
    """

    mu: float
    anchor: str = "global"
    name = "proximal"

    def extra_loss(self, ctx: ClientContext, model: torch.nn.Module) -> torch.Tensor:
        return 0.5 * self.mu * sq_distance(model, ctx.anchor(self.anchor))


@dataclass(frozen=True)
class PersonalHead(ClientHook):
    """The backbone's declared head stays on the client (FedPer, Arivazhagan et al. 2019;
    FedRep, Collins et al., ICML 2021): loaded over the received weights at the start of a
    round, saved into the client's state and excluded from the upload at its end."""

    name = "personal_head"

    def on_round_start(self, ctx: ClientContext) -> None:
        if "head" in ctx.state:
            P.set_params(ctx.model, ctx.state["head"])

    def on_round_end(self, ctx: ClientContext) -> None:
        keys = head_keys(ctx.model)
        ctx.state["head"] = P.get_params(ctx.model, keys)
        ctx.exclude_keys.update(keys)

    def personalize(self, ctx: ClientContext) -> None:
        self.on_round_start(ctx)
