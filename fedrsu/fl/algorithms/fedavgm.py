"""FedAvgM: Hsu, Qi and Brown, "Measuring the Effects of Non-Identical Data Distribution
for Federated Visual Classification", arXiv:1909.06335, 2019. Server momentum on the
averaged update: v = beta v + (w - avg), w = w - lr v (torch SGD's heavy ball).
momentum = 0 and server_lr = 1 is FedAvg. Defaults: beta = 0.9 (FedRSU reference), lr = 1.

The reference divides v by (1 + beta) after round 0; the paper does not (docs/ALGORITHMS.md)."""
from fedrsu.fl.algorithm import Algorithm, HParam, ServerOptSpec, register_algorithm


@register_algorithm("fedavgm", paper="Hsu et al., arXiv:1909.06335", kind="gfl",
                    display="FedAvgM", order=40, summary="server SGD with momentum on `w - avg`", hparams=(
    HParam("momentum", 0.9, "server momentum beta", "[0, 1)"),
    HParam("server_lr", 1.0, "server learning rate", "(0, 100]"),
))
def fedavgm(momentum: float, server_lr: float) -> Algorithm:
    return Algorithm(name="fedavgm", server_opt=ServerOptSpec("sgd", lr=server_lr, momentum=momentum))
