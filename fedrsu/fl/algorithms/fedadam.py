"""FedAdam, FedAdagrad and FedYogi: Reddi et al., "Adaptive Federated Optimization",
ICLR 2021. Presets of the server optimizer on the pseudo-gradient w - avg(w_k)
(:mod:`fedrsu.fl.server_opt`); clients run FedAvg's local training.

Defaults from the FedRSU reference configs: FedAdam lr 0.05, betas (0.9, 0.99), tau 0.01
(``example.yaml``); FedAdagrad lr 0.1, beta1 0.9, tau 0.1 (``9.4_per``). FedYogi has no
reference config and takes FedAdam's values."""
from fedrsu.fl.algorithm import Algorithm, HParam, ServerOptSpec, register_algorithm


def _hparams(lr: float, beta1: float, beta2: float, tau: float) -> tuple[HParam, ...]:
    return (HParam("server_lr", lr, "server learning rate eta", "(0, 100]"), HParam("beta1", beta1, "first-moment decay", "[0, 1)"),
            HParam("beta2", beta2, "second-moment decay (unused by adagrad)", "[0, 1)"), HParam("tau", tau, "adaptivity tau (eps)", "(0, 10]"))


def _fedopt(name: str, rule: str, server_lr: float, beta1: float, beta2: float, tau: float) -> Algorithm:
    return Algorithm(name=name, server_opt=ServerOptSpec(rule, lr=server_lr, betas=(beta1, beta2), tau=tau))


@register_algorithm("fedadam", paper="Reddi et al., ICLR 2021 (FedAdam)", kind="gfl",
                    display="FedAdam", order=80, summary="server Adam on the pseudo-gradient",
                    hparams=_hparams(0.05, 0.9, 0.99, 0.01))
def fedadam(server_lr: float, beta1: float, beta2: float, tau: float) -> Algorithm:
    return _fedopt("fedadam", "adam", server_lr, beta1, beta2, tau)


@register_algorithm("fedadagrad", paper="Reddi et al., ICLR 2021 (FedAdagrad)", kind="gfl",
                    display="FedAdagrad", order=90, summary="server Adagrad (Algorithm 2)",
                    hparams=_hparams(0.1, 0.9, 0.99, 0.1))
def fedadagrad(server_lr: float, beta1: float, beta2: float, tau: float) -> Algorithm:
    return _fedopt("fedadagrad", "adagrad", server_lr, beta1, beta2, tau)


@register_algorithm("fedyogi", paper="Reddi et al., ICLR 2021 (FedYogi)", kind="gfl",
                    display="FedYogi", order=100, summary="server Yogi (Algorithm 2)",
                    hparams=_hparams(0.05, 0.9, 0.99, 0.01))
def fedyogi(server_lr: float, beta1: float, beta2: float, tau: float) -> Algorithm:
    return _fedopt("fedyogi", "yogi", server_lr, beta1, beta2, tau)
