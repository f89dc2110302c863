"""The Ray runtime: client actors + server actor give the in-process results."""
import numpy as np
import pytest

from fedrsu.fl.wire import Distribution
from fedrsu.sceneflow.model import build_model, initial_params
from fedrsu.config import ConfigError
from fedrsu.fl.wire import ClientUpdate
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.fl.plan import plan_clients
from fedrsu.fl.algorithms import build_algorithm

from conftest import tiny_config

pytestmark = pytest.mark.slow


def _run_on_ray(cfg):
    import ray

    from actors.launch import start_server

    handle = start_server(cfg)
    try:
        history, records = [], []
        while not ray.get(handle.actor.done.remote()):
            report = ray.get(handle.actor.step_report.remote())
            history.append(report.metrics)
            records.append(report.record)
        info = ray.get(handle.actor.info.remote())
        puts = ray.get(handle.actor.weight_puts.remote())
        return history, info, puts, records
    finally:
        handle.stop()


def test_ray_run_equals_in_process_run_for_one_seed(ray_local):
    cfg = tiny_config(fl={"algorithm": "fedavg", "rounds": 2, "participation": 0.67})
    local_hist = in_process_experiment(cfg).run()
    ray_hist, info, puts, records = _run_on_ray(cfg)
    assert len(ray_hist) == len(local_hist) == 2
    for a, b in zip(local_hist, ray_hist):
        assert a["participation/sampled"] == b["participation/sampled"]
        for key in a:
            if key.startswith(("seen/", "unseen/", "client/", "pfl/", "train/")):
                assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-7), key
    # one client actor per client spec (3 training + 1 unseen), each in its own process
    assert len(info["clients"]) == 4 and len({c["pid"] for c in info["clients"].values()}) == 4
    # the global weights go out with one ray.put per round (plus the initial model)
    assert puts == cfg.fl.rounds + 1
    # the server's participation record of each round: who was sampled, arrived, dropped; bytes per client
    for r, (rec, local) in enumerate(zip(records, local_hist)):
        assert rec["round"] == r and len(rec["sampled"]) == local["participation/sampled"] == 2
        assert rec["arrived"] == rec["sampled"] and rec["dropped"] == {} and rec["restored"] == []
        assert set(rec["client_bytes_up"]) == set(rec["arrived"]) and sum(rec["client_bytes_up"].values()) == rec["bytes_up"]


def test_updates_carry_weights_and_numbers_only(ray_local):
    from actors.ray_executor import RayExecutor

    cfg = tiny_config(fl={"algorithm": "fedavg", "rounds": 1})
    plan = plan_clients(cfg, build_algorithm("fedavg"))
    executor = RayExecutor(plan, cfg, client_cpus=0.25, torch_threads=1)
    try:
        params = initial_params(cfg)
        out = executor.fit(0, list(plan.population), Distribution(shared=params), {})
        keys = set(build_model(cfg).state_dict())
        for cid, upd in out.items():
            assert isinstance(upd, ClientUpdate), upd
            assert set(upd.params) == keys and upd.extras == {}
            assert upd.nbytes == sum(v.nbytes for v in params.values())
            assert upd.num_samples == executor.info[cid]["num_train"] > 0
        assert executor.puts == 1
    finally:
        executor.close()


def test_impossible_resources_fail_before_anything_starts(ray_local):
    from actors.launch import start_server, trial_resources
    from actors.resources import ResourceError

    with pytest.raises(ConfigError) as err:
        trial_resources(tiny_config(runtime={"client_cpus": 8.0}))
    assert err.value.key == "runtime.client_cpus" and "largest node has 2" in str(err.value)
    with pytest.raises(ResourceError, match="needs 6.05 CPUs"):
        start_server(tiny_config(runtime={"client_cpus": 1.5}))
    res = trial_resources(tiny_config())
    assert res.num_clients == 4 and res.total_cpus <= 2.0 and res.client_cpus == pytest.approx(0.48)
    assert np.isclose(sum(b.get("CPU", 0) for b in res.bundles), res.total_cpus)
    # no GPUs on this Ray: no bundle asks for one; every actor's bundle reserves its memory
    assert res.client_gpus == 0 and all("GPU" not in b and b["memory"] > 0 for b in res.bundles[1:])
