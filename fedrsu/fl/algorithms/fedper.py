"""FedPer: Arivazhagan et al., "Federated Learning with Personalization Layers",
arXiv:1912.00818, 2019. Base layers are federated (FedAvg), the personalization layers
(the backbone's declared ``head_prefixes``, buffers included) never leave the client:
each round the client trains all layers from the received base and its own head, and
uploads the base only. Personalised evaluation uses the client's own head."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, register_algorithm
from fedrsu.fl.algorithms._common import PersonalHead


@register_algorithm("fedper", paper="Arivazhagan et al., arXiv:1912.00818", kind="pfl",
                    display="FedPer", order=150, summary="the backbone's head stays on the client")
def fedper() -> Algorithm:
    return Algorithm(name="fedper", phases=(ClientPhase(hooks=(PersonalHead(),)),))
