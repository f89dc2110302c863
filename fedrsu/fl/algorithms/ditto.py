"""Ditto: Li, Hu, Beirami and Smith, "Ditto: Fair and Robust Federated Learning Through
Personalization", ICML 2021 (Algorithm 1).

Each round a client (1) trains the received global model w^t as FedAvg does and uploads it,
(2) trains its persistent personal model v_k on  F_k(v) + (lambda/2)||v - w^t||^2, the
proximal target being the *received* global model w^t. The server averages the uploaded
global-model updates. lambda = 0 makes v_k exactly the Local baseline's model.

The FedRSU reference deviates: its server averages the personal models, and its proximal
target is the client's post-update global copy (docs/ALGORITHMS.md). Defaults: lambda = 0.01
and one global epoch (reference ``mu`` and ``ep_local``); the personal model trains
``train.local_epochs``."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, HParam, register_algorithm
from fedrsu.fl.algorithms._common import ProximalTerm


@register_algorithm("ditto", paper="Li et al., ICML 2021", kind="pfl",
                    display="Ditto", order=140, summary="personal model with `+ lam/2 ||v - w_t||^2`", hparams=(
    HParam("lam", 0.01, "weight lambda of the personal model's proximal term to the global model", "[0, 1000]"),
    HParam("global_epochs", 1.0, "local epochs on the global model per round", "(0, 1000]"),
))
def ditto(lam: float, global_epochs: float) -> Algorithm:
    if lam < 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    return Algorithm(name="ditto", phases=(ClientPhase("global", epochs=global_epochs),
                                           ClientPhase("personal", hooks=(ProximalTerm(lam),))), eval_model="personal")
