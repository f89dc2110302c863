"""FedRep: Collins, Hassani, Mokhtari and Shakkottai, "Exploiting Shared Representations
for Personalized Federated Learning", ICML 2021 (Algorithm 1). Each round the client first
trains its own head with the received body frozen (``head_epochs``), then the body with the
head frozen (``body_epochs``); the body is averaged, the head never leaves the client.
Defaults: one epoch each (FedRSU reference: num_local_epochs for both; the paper uses more
head epochs, e.g. 10)."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, HParam, register_algorithm
from fedrsu.fl.algorithms._common import PersonalHead


@register_algorithm("fedrep", paper="Collins et al., ICML 2021", kind="pfl",
                    display="FedRep", order=160, summary="head epochs (body frozen), then body epochs (head frozen)",
                    hparams=(
    HParam("head_epochs", 1.0, "epochs training the personal head, body frozen", "(0, 1000]"),
    HParam("body_epochs", 1.0, "epochs training the shared body, head frozen", "(0, 1000]"),
))
def fedrep(head_epochs: float, body_epochs: float) -> Algorithm:
    return Algorithm(name="fedrep", phases=(ClientPhase(epochs=head_epochs, trainable="head", hooks=(PersonalHead(),)),
                                            ClientPhase(epochs=body_epochs, trainable="body")))
