"""Local learning baseline (FedRSU paper Sec. V-B): every client trains its own model on
its own data and never communicates; evaluation uses each client's own model. A client receives the
initial weights once, its common starting point, and nothing after (:func:`~fedrsu.fl.algorithm.send_until_seeded`)."""
from fedrsu.fl.algorithm import Algorithm, ClientPhase, RecordSeeded, register_algorithm, send_until_seeded


@register_algorithm("local", paper="FedRSU (Wang et al.), local-learning baseline", kind="baseline",
                    display="Local Learning", order=20, summary="personal model only, nothing uploaded")
def local() -> Algorithm:
    return Algorithm(name="local", phases=(ClientPhase(model="personal"),), upload="none", eval_model="personal",
                     distribute=send_until_seeded, server_hooks=(RecordSeeded(),))
