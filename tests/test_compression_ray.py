"""fl.compression on Ray: the client actors send the encoded update (the object Ray stores for a returned
ClientUpdate is its encoded arrays plus a small header, not float32), the weights equal the in-process run's,
and error feedback's residual lives with each client in hosting actors that park and rebuild it."""
import numpy as np
import pytest

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.fl.compression.params import RESIDUAL_KEY, CompressedParams
from fedrsu.fl.plan import plan_clients

from test_compression_round import CLIENTS, RecordingExecutor, run, small

pytestmark = pytest.mark.slow

HEADER_PER_TENSOR = 300  # bytes of pickle around each encoded tensor (its name, the Encoded value, shape, dtype)


def _ef(rounds: int = 3, **fl):
    return small("bf16", rounds=rounds, compression={"error_feedback": True}, **fl)


@pytest.fixture(scope="module")
def actors(ray_local):
    from ray.util.placement_group import remove_placement_group

    from actors.launch import create_placement, trial_resources
    from bench.tools.actor_reuse import ReusableActorsExecutor

    cfg = _ef()
    res = trial_resources(cfg)
    placement = create_placement(res)
    executor = ReusableActorsExecutor(plan_clients(cfg, build_algorithm("fedavg")), cfg, res.client_cpus,
                                      res.torch_threads, placement)
    yield list(executor.hosts)
    executor.close()
    remove_placement_group(placement.group)


def assert_same_params(a, b) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-7, err_msg=k)


def test_ray_moves_the_encoded_update_and_equals_in_process(actors):
    from ray._private.worker import global_worker

    from bench.tools.actor_reuse import reusing_local_server

    local, params, _ = run(_ef())
    with reusing_local_server(_ef(), actors) as exp:
        spy = RecordingExecutor(exp.wire._inner)
        exp.wire._inner = spy
        remote = [exp.step() for _ in range(3)]
        assert_same_params(params, exp.state.params)
        states = exp.executor.get_client_states()
    assert [m[S.COMM_BYTES_UP] for m in remote] == [m[S.COMM_BYTES_UP] for m in local]
    assert all(np.any(np.abs(v) > 0) for c in CLIENTS for v in states[c]["state"][RESIDUAL_KEY].values())
    context = global_worker.get_serialization_context()
    float32 = P.nbytes(params)
    for results, m in zip(spy.results, remote):
        for c, update in results.items():
            assert isinstance(update.params, CompressedParams)
            logged = m[S.comm_client_bytes(c, "up")]
            stored = context.serialize(update).total_bytes  # what Ray stores and moves for the returned object
            assert logged <= stored <= logged + HEADER_PER_TENSOR * len(update.params) + 4096
            assert stored < 0.6 * float32  # bf16: half of float32, and about 140 header bytes per tensor of the tiny model


def test_hosting_actors_park_the_residual_with_the_client(actors):
    """Two clients per actor, one built at a time: each call rebuilds the other from its parked state, residual
    included; the weights equal the in-process (never parked) run's."""
    from bench.tools.actor_reuse import reusing_local_server

    _, params, _ = run(_ef())
    cfg = _ef(runtime={"clients_per_actor": 2, "live_clients_per_actor": 1})
    with reusing_local_server(cfg, actors) as exp:
        exp.run()
        assert len(exp.executor.hosts) == 1 and not exp.executor.preload
        assert_same_params(params, exp.state.params)


def test_a_compressed_download_is_what_the_actors_receive(actors):
    """``comm/bytes_down`` is the encoded broadcast, and it is what the client actors count as received."""
    import ray

    from bench.tools.actor_reuse import reusing_local_server

    cfg = small("none", rounds=1, compression={"download": "bf16"})
    with reusing_local_server(cfg, actors) as exp:
        before = {}
        for got in ray.get([a.received_bytes.remote() for a in exp.executor.hosts]):
            before.update(got)
        (m,) = exp.run()
        received = {}
        for got in ray.get([a.received_bytes.remote() for a in exp.executor.hosts]):
            received.update(got)
    float32 = P.nbytes(exp.state.params)
    assert sum(received.values()) - sum(before.values()) == m[S.COMM_BYTES_DOWN]
    assert 0.49 * len(CLIENTS) * float32 < m[S.COMM_BYTES_DOWN] < 0.51 * len(CLIENTS) * float32
