"""A 200-client population on the Ray runtime with actors hosting many clients
(``runtime.clients_per_actor: auto``, a few built at a time): the same weights and metrics as
in process (Ditto: personal state parked and rebuilt), two rounds at 10 % participation, each actor builds
only the clients it is asked for, and the run keeps the personal models of its evaluated subset only."""
import numpy as np
import pytest

from fedrsu.config import config_from_dict
from fedrsu.runs.in_process import in_process_experiment

pytestmark = pytest.mark.slow


def population_cfg(cache: str, **runtime):
    return config_from_dict({
        "data": {"cache_dir": cache, "num_points": 64, "population": {"count": 200, "unseen": 1, "eval_clients": 4}},
        "model": {"preset": "tiny"}, "train": {"batch_size": 2, "max_local_steps": 1},
        "eval": {"max_pairs": 1, "batch_size": 1},
        "fl": {"algorithm": "ditto", "rounds": 2, "participation": 0.1},
        "runtime": {"torch_threads": 1, **runtime}})


def test_a_200_client_population_on_hosting_actors_equals_in_process(ray_local, tmp_path):
    from actors.launch import local_server
    from actors.server_actor import final_models
    from fedrsu.common import tracking_schema as S

    cache = str(tmp_path)
    local = in_process_experiment(population_cfg(cache))
    expected = local.run()
    cfg = population_cfg(cache, clients_per_actor="auto", live_clients_per_actor=8)
    with local_server(cfg) as exp:
        ex = exp.executor
        assert 1 <= len(ex.hosts) <= 2 and not ex.preload  # 201 clients on 2 cores, built when first used
        assert len(exp.plan.specs) == 201 and not ex.host_of  # a client gets its actor when it is first used
        got = exp.run()
        built = {c for c, info in ex.refresh_info().items() if "num_train" in info}
        models = final_models(exp)  # a personalising run keeps its evaluated subset's models, not 200
        assert set(models) == {S.GLOBAL_MODEL} | {S.client_model(c) for c in exp.plan.seen}
        for k, v in local.state.params.items():
            np.testing.assert_allclose(exp.state.params[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
    asked = {c for m in got for c in m["participants"]["asked"]}
    assert [m["participants"] for m in got] == [m["participants"] for m in expected]
    for key in ("train/loss", "seen/epe3d", "unseen/epe3d"):
        assert got[-1][key] == pytest.approx(expected[-1][key], rel=1e-5), key
    # at most live_clients_per_actor stay built per actor; every built one was asked to train or evaluate, and
    # each round's new clients went to the actor with the fewest of that round's clients
    assert len(built) <= 8 * len(ex.host_specs) and built <= asked | set(exp.plan.seen) | set(exp.plan.unseen)
    assert set(ex.host_of) == asked | set(exp.plan.seen) | set(exp.plan.unseen)
    if len(ex.hosts) == 2:
        for m in got:
            per_actor = [sum(1 for c in m["participants"]["asked"] if ex.host_of[c] == h) for h in (0, 1)]
            assert abs(per_actor[0] - per_actor[1]) <= max(2, len(m["participants"]["asked"]) // 10), per_actor
