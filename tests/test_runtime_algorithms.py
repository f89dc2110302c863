"""Every registered algorithm runs through the Ray executor (client actors) and gives, for one
seed, the weights and metrics of the in-process executor, with one client per actor and with
actors hosting several clients (``runtime.clients_per_actor``; parked and rebuilt between calls
when ``runtime.live_clients_per_actor`` is 1); the simulated straggler clock drops the same
clients on both. One set of client actors serves every algorithm (actor reuse, a test tool in
``bench/tools/actor_reuse.py``: each run reconfigures them), so the test pays the actors' start-up once."""
import functools
import math

import numpy as np
import pytest

from fedrsu.fl.algorithms import algorithm_names, build_algorithm
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.fl.plan import plan_clients

from conftest import tiny_config

pytestmark = pytest.mark.slow

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]


def small(algorithm: str, runtime: dict | None = None, **fl):
    return tiny_config(data={"clients": CLIENTS, "unseen_clients": [], "num_points": 64},
                       train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                       fl={"algorithm": algorithm, "rounds": 2, **fl}, runtime=runtime or {})


@functools.lru_cache(maxsize=None)
def in_process_run(name: str):
    """The in-process reference run of ``small(name)``: its metric history and final global weights."""
    exp = in_process_experiment(small(name))
    return exp.run(), exp.state.params


def assert_same_params(a, b) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-7, err_msg=k)


@pytest.fixture(scope="module")
def actors(ray_local):
    """Client actors for the largest plan of this module (Central: pooled client + 2 seen)."""
    from ray.util.placement_group import remove_placement_group

    from actors.launch import create_placement, trial_resources
    from bench.tools.actor_reuse import ReusableActorsExecutor

    cfg = small("central")
    res = trial_resources(cfg)
    placement = create_placement(res)
    executor = ReusableActorsExecutor(plan_clients(cfg, build_algorithm("central")), cfg, res.client_cpus,
                                      res.torch_threads, placement)
    yield list(executor.hosts)
    executor.close()
    remove_placement_group(placement.group)


def assert_same_metrics(local: list[dict], remote: list[dict]) -> None:
    assert len(local) == len(remote)
    for a, b in zip(local, remote):
        keys = {k for k in a if not k.startswith("time/")}
        assert keys == {k for k in b if not k.startswith("time/")}
        for k in keys:
            if isinstance(a[k], dict):  # the round's participants record (asked, dropped): equal on both
                assert a[k] == b[k], k
            elif isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k]), k
            else:
                assert b[k] == pytest.approx(a[k], rel=1e-5, abs=1e-7), k


@pytest.mark.parametrize("name", algorithm_names())
def test_algorithm_on_ray_equals_in_process(actors, name):
    from bench.tools.actor_reuse import reusing_local_server

    local, params = in_process_run(name)
    with reusing_local_server(small(name), actors) as exp:
        remote = exp.run()
        assert len(exp.executor.hosts) == len(exp.executor.info) == len(exp.plan.specs)  # one actor per client spec
        assert_same_params(params, exp.state.params)
    assert_same_metrics(local, remote)
    assert "seen/epe3d" in remote[-1] and math.isfinite(remote[-1]["seen/epe3d"])


@pytest.mark.parametrize("name", algorithm_names())
def test_algorithm_with_actors_hosting_several_clients_equals_in_process(actors, name):
    """Two clients per actor, and each actor keeps one built at a time: every call of the other one
    rebuilds it from its parked state. Same weights and metrics as one client per actor."""
    from bench.tools.actor_reuse import reusing_local_server

    local, params = in_process_run(name)
    cfg = small(name, runtime={"clients_per_actor": 2, "live_clients_per_actor": 1})
    with reusing_local_server(cfg, actors) as exp:
        remote = exp.run()
        ex = exp.executor
        assert len(ex.hosts) == math.ceil(len(exp.plan.specs) / 2) and not ex.preload
        info = ex.refresh_info()  # clients get their actor when first used: all of them have been by now
        assert {i["hosted"] for i in info.values()} <= {1, 2} and len(info) == len(exp.plan.specs)
        assert_same_params(params, exp.state.params)
    assert_same_metrics(local, remote)


def test_simulated_stragglers_drop_the_same_clients_on_ray(actors):
    from bench.tools.actor_reuse import reusing_local_server

    stragglers = {"policy": "deadline", "deadline_s": 1.5, "assign": {"ips300/PC1": "rural"}}
    cfg = small("fedavg", stragglers=stragglers)
    local = in_process_experiment(cfg)
    hist = local.run()
    with reusing_local_server(cfg, actors) as exp:
        assert_same_metrics(hist, exp.run())
    assert all(h["participation/dropped"] == 1 for h in hist)  # the rural RSU (2 s per step) misses 1.5 s
