"""FedAvg: McMahan et al., "Communication-Efficient Learning of Deep Networks from
Decentralized Data", AISTATS 2017. Local training from the broadcast weights, then the
sample-weighted mean of the uploaded weights (FedRSU paper Eq. (6))."""
from fedrsu.fl.algorithm import Algorithm, register_algorithm


@register_algorithm("fedavg", paper="McMahan et al., AISTATS 2017", kind="gfl",
                    display="FedAvg", order=30, summary="sample-weighted mean (paper Eq. (6))")
def fedavg() -> Algorithm:
    return Algorithm(name="fedavg")
