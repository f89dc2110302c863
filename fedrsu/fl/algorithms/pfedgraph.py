"""pFedGraph: Ye, Ni, Wu, Chen and Wang, "Personalized Federated Learning with Inferred
Collaboration Graphs", ICML 2023.

Server: for the round's participants, model similarity is the cosine of their updates
from the initial global model, d_ij = -cos(dw_i, dw_j) (set to -1 below -0.9, as in the
authors' code). Client i's row of the collaboration graph solves
    min_{a in simplex}  lam ||a||^2 + (d_i - 2 lam p)^T a        (p: sample shares)
= the Euclidean projection of p - d_i / (2 lam) onto the simplex, solved exactly by sorting
(Held, Wolfe and Crowder 1974; Duchi et al., ICML 2008). Client i then receives its own
aggregate sum_j a_ij w_j and trains from it with the regulariser  -alpha cos(w, aggregate)
(from round 1 on). Its trained model is its personal model. The global model (seen/unseen
metrics) is the FedAvg average. Defaults: lam 0.1, alpha 0.1 (FedRSU reference)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.algorithm import (Algorithm, ClientContext, ClientHook, ClientPhase, HParam, ServerContext,
                              ServerHook, register_algorithm, trainable_params)
from fedrsu.fl.wire import Distribution

KEY = "pfedgraph"


def project_to_simplex(v: np.ndarray) -> np.ndarray:
    """argmin_{x >= 0, sum x = 1} ||x - v||^2, exactly (sort-based)."""
    u = np.sort(np.asarray(v, np.float64))[::-1]
    css = np.cumsum(u) - 1.0
    rho = np.nonzero(u - css / np.arange(1, len(u) + 1) > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1), 0.0)


def graph_weights(deltas: np.ndarray, shares: np.ndarray, lam: float) -> np.ndarray:
    """The collaboration graph: row i holds client i's aggregation weights over all rows."""
    unit = deltas / np.maximum(np.linalg.norm(deltas, axis=1, keepdims=True), 1e-12)
    d = -(unit @ unit.T)
    d[d < -0.9] = -1.0
    return np.stack([project_to_simplex(shares - d[i] / (2 * lam)) for i in range(len(d))])


@dataclass(frozen=True)
class CosineToAggregate(ClientHook):
    alpha: float
    name = "pfedgraph"

    def extra_loss(self, ctx: ClientContext, model: torch.nn.Module) -> torch.Tensor | None:
        if ctx.round == 0 or self.alpha == 0:
            return None
        anchor = ctx.anchor()
        w = torch.cat([p.reshape(-1) for k, p in trainable_params(model) if k in anchor])
        a = torch.cat([anchor[k].reshape(-1) for k, _ in trainable_params(model) if k in anchor])
        return -self.alpha * torch.nn.functional.cosine_similarity(w, a, dim=0)

    def on_round_end(self, ctx: ClientContext) -> None:
        ctx.state["personal"] = P.get_params(ctx.model)


@dataclass(frozen=True)
class CollaborationGraph(ServerHook):
    lam: float
    name = "pfedgraph"

    def after_aggregate(self, ctx: ServerContext) -> None:
        st = ctx.state.setdefault(KEY, {"models": {}, "graph": {}})
        st.setdefault("init", {k: np.array(ctx.old_params[k]) for k in ctx.trainable})
        ups = [u for u in ctx.updates if u.params is not None]
        keys = sorted(st["init"])
        deltas = np.stack([P.flat(u.params, keys) - P.flat(st["init"], keys) for u in ups])
        n = np.array([float(u.num_samples) for u in ups])
        weights = graph_weights(deltas, n / n.sum(), self.lam)
        for i, u in enumerate(ups):
            st["models"][u.client_id] = P.weighted_average([v.params for v in ups], list(weights[i]))
            st["graph"][u.client_id] = {v.client_id: float(w) for v, w in zip(ups, weights[i])}


def personalised_distribution(global_params: P.Params, client_ids: list[str], server_state: dict[str, Any],
                              extras: Mapping[str, P.Params]) -> Distribution:
    models = server_state.get(KEY, {}).get("models", {})
    return Distribution(shared=global_params, per_client={c: models[c] for c in client_ids if c in models}, extras=dict(extras))


@register_algorithm("pfedgraph", paper="Ye et al., ICML 2023", kind="pfl",
                    display="pFedGraph", order=180, summary="per-client aggregation weights from a similarity graph",
                    hparams=(
    HParam("lam", 0.1, "graph regulariser lambda pulling each row towards the sample shares p", "(0, 1000]"),
    HParam("alpha", 0.1, "weight of the local cosine regulariser to the personalised aggregate", "[0, 1000]"),
))
def pfedgraph(lam: float, alpha: float) -> Algorithm:
    if lam <= 0 or alpha < 0:
        raise ValueError(f"need lam > 0 and alpha >= 0, got lam={lam}, alpha={alpha}")
    return Algorithm(name="pfedgraph", phases=(ClientPhase(hooks=(CosineToAggregate(alpha),)),),
                     distribute=personalised_distribution, server_hooks=(CollaborationGraph(lam),), eval_model="personal")
