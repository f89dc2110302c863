"""Central learning baseline (FedRSU paper Sec. V-B): all training clients' data pooled
in one place; one round is one local pass over the pooled data (an upper reference that
FL is meant to approach without moving raw points)."""
from fedrsu.fl.algorithm import Algorithm, register_algorithm


@register_algorithm("central", paper="FedRSU (Wang et al.), central-learning baseline", kind="baseline",
                    display="Central Learning", order=10, summary="one client holding every training client's data")
def central() -> Algorithm:
    return Algorithm(name="central", pooled_data=True)
