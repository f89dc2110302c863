"""FedProx: Li et al., "Federated Optimization in Heterogeneous Networks", MLSys 2020.
FedAvg whose local objective adds (mu/2)||w - w^t||^2 to the loss (Eq. (2)); mu = 0 is
FedAvg. Default mu = 0.01 (FedRSU reference)."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, HParam, register_algorithm
from fedrsu.fl.algorithms._common import ProximalTerm

MU = HParam("mu", 0.01, "weight of the proximal term (mu/2)||w - w_global||^2", "[0, 1000]")


def fedprox_phase(mu: float) -> ClientPhase:
    if mu < 0:
        raise ValueError(f"mu must be >= 0, got {mu}")
    return ClientPhase(hooks=(ProximalTerm(mu),))


@register_algorithm("fedprox", paper="Li et al., MLSys 2020", kind="gfl",
                    display="FedProx", order=50, summary="`+ mu/2 ||w - w_t||^2`", hparams=(MU,))
def fedprox(mu: float) -> Algorithm:
    return Algorithm(name="fedprox", phases=(fedprox_phase(mu),))
