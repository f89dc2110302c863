"""``comm/bytes_down`` is what crosses to the clients: Local (paper Sec. V-B) sends each client its starting
weights once and nothing after; a broadcasting algorithm sends the round's weights to every trained client."""
import pytest

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.experiment import Experiment
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.sceneflow.model import initial_model, initial_params

from conftest import TINY_CLIENTS, tiny_config

ROUNDS = 3


def _bytes_down(exp: Experiment) -> list[int]:
    return [int(exp.step()[S.COMM_BYTES_DOWN]) for _ in range(ROUNDS)]


def test_local_sends_the_starting_weights_once_and_fedavg_every_round():
    for algorithm, expected_later in (("local", 0), ("fedavg", None)):
        cfg = tiny_config(fl={"algorithm": algorithm, "rounds": ROUNDS}, train={"max_local_steps": 1})
        model_bytes = P.nbytes(initial_params(cfg))
        exp = in_process_experiment(cfg)
        try:
            down = _bytes_down(exp)
        finally:
            exp.close()
        first = len(TINY_CLIENTS) * model_bytes
        later = first if expected_later is None else expected_later
        assert down == [first] + [later] * (ROUNDS - 1), algorithm


def test_a_local_client_that_lost_its_model_says_so_instead_of_training_from_scratch():
    cfg = tiny_config(fl={"algorithm": "local", "rounds": ROUNDS}, train={"max_local_steps": 1})
    exp = in_process_experiment(cfg)
    try:
        exp.step()
        client = exp.executor._clients[TINY_CLIENTS[0]]
        client.state.pop("personal")  # the state a lost process would take with it
        with pytest.raises(RuntimeError, match="sent no weights .* holds none"):
            client.fit(1, None, {}, None)
    finally:
        exp.close()


@pytest.mark.slow
def test_on_ray_the_logged_bytes_are_the_bytes_the_actors_received(ray_local):
    import ray

    from actors.ray_executor import RayExecutor

    for algorithm in ("local", "fedavg"):
        cfg = tiny_config(fl={"algorithm": algorithm, "rounds": ROUNDS}, train={"max_local_steps": 1})
        made: list[RayExecutor] = []

        def ray_executor(plan, c):
            made.append(RayExecutor(plan, c, client_cpus=0.25, torch_threads=1, hosts=1))
            return made[-1]

        exp = Experiment(cfg, ray_executor, initial_model)
        try:
            logged = sum(_bytes_down(exp))
            actors = made[0].hosts
            received = {}
            for got in ray.get([a.received_bytes.remote() for a in actors]):
                received.update(got)
        finally:
            exp.close()
        assert sum(received.values()) == logged > 0, algorithm
        if algorithm == "local":
            assert logged == len(TINY_CLIENTS) * P.nbytes(initial_params(cfg))
