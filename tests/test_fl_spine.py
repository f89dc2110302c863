"""The spine's FL behaviour in process: sampling, Local, Central, FedAvg end to end."""
import numpy as np
import pytest

from fedrsu.data.training.sources import load_client_data
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.fl.participation import clients_per_round, sample_clients
from fedrsu.fl.plan import CENTRAL_ID

from conftest import TINY_CLIENTS, tiny_config


def test_sampling_depends_only_on_seed_and_round():
    pop = [f"c{i}" for i in range(17)]
    a = [sample_clients(3, r, pop, 0.5) for r in range(10)]
    assert a == [sample_clients(3, r, pop, 0.5) for r in range(10)]
    assert all(len(s) == 8 == clients_per_round(17, 0.5) for s in a)  # floor(17 * 0.5), as the reference
    assert len({tuple(s) for s in a}) > 1  # rounds differ
    assert sample_clients(4, 0, pop, 0.5) != sample_clients(3, 0, pop, 0.5)
    assert sample_clients(3, 0, pop, 1.0) == pop


def test_every_algorithm_sees_the_same_clients_per_round():
    sampled = {}
    for algo in ("fedavg", "local"):
        cfg = tiny_config(fl={"algorithm": algo, "rounds": 3, "participation": 0.67, "eval_every": 3})
        exp = in_process_experiment(cfg)
        rounds = []
        while not exp.done:
            exp.step()
            rounds.append(exp.last_record.sampled)
        sampled[algo] = rounds
    assert sampled["fedavg"] == sampled["local"]
    assert all(len(r) == 2 for r in sampled["fedavg"])
    assert sampled["fedavg"] == [sample_clients(0, r, TINY_CLIENTS, 0.67) for r in range(3)]


def test_fedavg_trains_and_reports_the_protocol_metrics():
    exp = in_process_experiment(tiny_config(fl={"algorithm": "fedavg", "rounds": 2}))
    hist = exp.run()
    last = hist[-1]
    for key in ("seen/epe3d", "seen/accs", "seen/accr", "unseen/epe3d", "pfl/epe3d_mean", "pfl/epe3d_std", "train/loss"):
        assert np.isfinite(last[key]), key
    assert last["participation/sampled"] == 3 and last["comm/bytes_up"] > 0
    assert {k.split("/")[1] for k in last if k.startswith("client/")} == {"dair_v2x", "ips300"}
    assert hist[1]["train/loss"] < hist[0]["train/loss"] * 1.5


def test_local_never_uploads_and_keeps_personal_models():
    exp = in_process_experiment(tiny_config(fl={"algorithm": "local", "rounds": 2}))
    init = {k: v.copy() for k, v in exp.state.params.items()}
    hist = exp.run()
    assert hist[-1]["comm/bytes_up"] == 0
    assert all(np.array_equal(init[k], v) for k, v in exp.state.params.items())  # no global model change
    personal = exp.executor.personal_params(list(exp.plan.population))
    assert len(personal) == 3 and all(p is not None for p in personal.values())
    assert not np.allclose(personal[TINY_CLIENTS[0]]["head.1.weight"], personal[TINY_CLIENTS[1]]["head.1.weight"])


def test_central_pools_all_training_data_in_one_client():
    exp = in_process_experiment(tiny_config(fl={"algorithm": "central", "rounds": 1, "participation": 0.5}))
    assert exp.plan.population == (CENTRAL_ID,)
    pooled = exp.executor._clients[CENTRAL_ID]
    cfg = exp.cfg
    assert pooled.num_train == sum(len(load_client_data(cfg.data, c).train) for c in TINY_CLIENTS)
    assert all(exp.executor._clients[c].num_train == 0 for c in exp.plan.seen)  # evaluation-only holders
    m = exp.run()[-1]
    assert m["participation/sampled"] == 1 and np.isfinite(m["seen/epe3d"])


def test_checkpoint_restore_reproduces_the_next_round():
    cfg = tiny_config(fl={"algorithm": "fedavg", "rounds": 2})
    a = in_process_experiment(cfg)
    a.step()
    ckpt = a.checkpoint()
    second = a.step()
    b = in_process_experiment(cfg)
    b.restore(ckpt)
    again = b.step()
    assert again["round"] == 1
    assert again["seen/epe3d"] == pytest.approx(second["seen/epe3d"], rel=1e-6)
