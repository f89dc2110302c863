"""FedAvg + fine-tuning and FedProx + fine-tuning (FedRSU paper Sec. V-D, Table 4): the
global model of FedAvg (McMahan et al., AISTATS 2017) or FedProx (Li et al., MLSys 2020),
fine-tuned on each client's own training data for ``ft_epochs`` before it is evaluated on
that client's test split. Seen/unseen metrics use the global model unchanged."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, HParam, register_algorithm
from fedrsu.fl.algorithms.fedprox import MU, fedprox_phase

FT_EPOCHS = HParam("ft_epochs", 1.0, "local fine-tuning epochs before personalised evaluation", "(0, 1000]")


def _finetune(ft_epochs: float) -> ClientPhase:
    return ClientPhase(epochs=ft_epochs)


@register_algorithm("fedavg_ft", paper="McMahan et al., AISTATS 2017 + local fine-tuning", kind="pfl",
                    display="FedAvg+FT", order=120, summary="global model fine-tuned locally before pFL evaluation",
                    hparams=(FT_EPOCHS,))
def fedavg_ft(ft_epochs: float) -> Algorithm:
    return Algorithm(name="fedavg_ft", finetune=_finetune(ft_epochs))


@register_algorithm("fedprox_ft", paper="Li et al., MLSys 2020 + local fine-tuning", kind="pfl",
                    display="FedProx+FT", order=130, summary="FedProx's global model fine-tuned locally before pFL evaluation",
                    hparams=(MU, FT_EPOCHS))
def fedprox_ft(mu: float, ft_epochs: float) -> Algorithm:
    return Algorithm(name="fedprox_ft", phases=(fedprox_phase(mu),), finetune=_finetune(ft_epochs))
