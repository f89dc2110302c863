"""FedNova: Wang et al., "Tackling the Objective Inconsistency Problem in Heterogeneous
Federated Optimization", NeurIPS 2020 (Eq. (7)).

Clients that take different numbers of local steps tau_i (different data sizes, or partial
work of stragglers) pull FedAvg towards the optimum of sum_i p_i tau_i F_i. FedNova
averages normalised updates instead:  w = w + tau_eff * sum_i p_i (y_i - w) / a_i  with
tau_eff = sum_i p_i a_i and p_i the sample share. a_i = ||a_i||_1 of the local solver:
tau_i for plain SGD (and, as in the reference, for Adam), and
[tau - rho (1 - rho^tau) / (1 - rho)] / (1 - rho) for SGD with momentum rho.
Buffers (BatchNorm statistics) are sample-averaged, not normalised."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedrsu.common import params as P
from fedrsu.fl.algorithm import Algorithm, ClientContext, ClientHook, ClientPhase, register_algorithm, sample_weighted_mean

KEY = "fednova"


def solver_norm(steps: int, optimizer: str, momentum: float) -> float:
    """||a_i||_1 of Wang et al. (Sec. 4 / App.): the local solver's accumulated step weights."""
    if optimizer == "sgd" and momentum > 0:
        rho = momentum
        return (steps - rho * (1 - rho**steps) / (1 - rho)) / (1 - rho)
    return float(steps)


@dataclass(frozen=True)
class ReportSolverNorm(ClientHook):
    name = "fednova"

    def on_round_end(self, ctx: ClientContext) -> None:
        ctx.extras[KEY] = {"a_norm": np.array(solver_norm(ctx.steps, ctx.optimizer, ctx.momentum))}


def normalized_average(updates, global_params: P.Params, trainable: frozenset[str] = frozenset()) -> P.Params:
    ups = [u for u in updates if u.params is not None]
    out = sample_weighted_mean(ups, global_params)
    n = np.array([float(u.num_samples) for u in ups])
    p = n / n.sum()
    a = np.array([float(u.extras[KEY]["a_norm"]) if KEY in u.extras else float(u.steps) for u in ups])
    tau_eff = float(p @ a)
    for k in trainable:
        if k in out:
            x = np.asarray(global_params[k], np.float64)
            d = sum(pi / ai * (np.asarray(u.params[k], np.float64) - x) for pi, ai, u in zip(p, a, ups))
            out[k] = (x + tau_eff * d).astype(global_params[k].dtype)
    return out


@register_algorithm("fednova", paper="Wang et al., NeurIPS 2020", kind="gfl",
                    display="FedNova", order=70, summary="normalised average over local steps")
def fednova() -> Algorithm:
    return Algorithm(name="fednova", phases=(ClientPhase(hooks=(ReportSolverNorm(),)),), aggregate=normalized_average)
