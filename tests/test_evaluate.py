"""Evaluation protocols: seen union, configurable unseen clients, personalised summary and
the improved ratio against Local computed from two runs' logged metrics."""
import numpy as np
import pytest

from fedrsu.config import config_from_dict
from fedrsu.fl.evaluate import client_metrics, improved_ratio
from fedrsu.runs.in_process import in_process_experiment

SEEN = ["dair_v2x/yizhuang02", "ips300/PC1"]


def last_metrics(algorithm, unseen=("campus/rsu1",), hparams=None):
    cfg = config_from_dict({
        "data": {"clients": SEEN, "unseen_clients": list(unseen), "num_points": 64},
        "train": {"max_local_steps": 1, "batch_size": 2}, "eval": {"max_pairs": 1, "batch_size": 1},
        "fl": {"algorithm": algorithm, "rounds": 1, "hparams": hparams or {}},
    })
    return in_process_experiment(cfg).run()[-1]


def test_client_metrics_parses_ids_with_slashes():
    flat = {"client/dair_v2x/yizhuang02/epe3d": 0.2, "client/dair_v2x/yizhuang02/accs": 0.5, "seen/epe3d": 0.1}
    assert client_metrics(flat) == {"dair_v2x/yizhuang02": {"epe3d": 0.2, "accs": 0.5}}


def test_improved_ratio_counts_clients_better_than_local():
    run = {"client/a/epe3d": 0.1, "client/b/epe3d": 0.4, "client/c/epe3d": 0.2, "client/a/accs": 0.9, "client/b/accs": 0.1}
    local = {"client/a/epe3d": 0.2, "client/b/epe3d": 0.3, "client/c/epe3d": 0.3, "client/a/accs": 0.5, "client/b/accs": 0.5}
    out = improved_ratio(run, local)
    assert out["epe3d_improved_ratio"] == pytest.approx(2 / 3)  # lower is better
    assert out["accs_improved_ratio"] == pytest.approx(1 / 2)  # higher is better
    assert out["epe3d_mean"] == pytest.approx(np.mean([0.1, 0.4, 0.2])) and out["epe3d_std"] == pytest.approx(np.std([0.1, 0.4, 0.2]))
    assert out["clients"] == 3
    with pytest.raises(ValueError, match="share no client"):
        improved_ratio(run, {"client/z/epe3d": 1.0})


def test_seen_is_the_union_and_unseen_is_configurable():
    m = last_metrics("fedavg", unseen=("campus/rsu1", "campus/rsu2"))
    per_client = client_metrics(m)
    assert set(per_client) == set(SEEN)
    # one test pair per client: the union mean is the mean over clients
    assert m["seen/epe3d"] == pytest.approx(np.mean([per_client[c]["epe3d"] for c in SEEN]))
    assert m["pfl/epe3d_mean"] == pytest.approx(m["seen/epe3d"])  # FedAvg's pFL model is the global one
    assert "unseen/epe3d" in m
    assert not any(k.startswith("unseen/") for k in last_metrics("fedavg", unseen=()))


def test_personalised_run_against_local_gives_an_improved_ratio():
    ft, local = last_metrics("fedavg_ft"), last_metrics("local")
    assert ft["pfl/epe3d_mean"] != pytest.approx(ft["seen/epe3d"])  # fine-tuned models differ from the global one
    out = improved_ratio(ft, local)
    assert 0.0 <= out["epe3d_improved_ratio"] <= 1.0 and out["clients"] == 2


def test_zero_flow_reference_is_logged_and_does_not_depend_on_the_model():
    """Every evaluation also scores zero flow on the same test points (the comparison table's reference row):
    the same numbers for a global model (FedAvg) and for each client's own models (Local)."""
    from fedrsu.common import tracking_schema as S
    from fedrsu.runs.in_process import in_process_experiment
    from tests.conftest import tiny_config

    got = {}
    for alg in ("fedavg", "local"):
        cfg = tiny_config(fl={"algorithm": alg, "rounds": 1}, train={"max_local_steps": 1},
                          data={"clients": ["dair_v2x/yizhuang02", "ips300/PC1"], "num_points": 128}, eval={"max_pairs": 2})
        exp = in_process_experiment(cfg)
        try:
            got[alg] = exp.run()[-1]
        finally:
            exp.close()
    for scope in (S.SEEN, S.UNSEEN):
        key = S.zero_flow_metric(scope, "epe3d")
        assert got["fedavg"][key] > 0 and got["fedavg"][key] == got["local"][key], scope
        assert got["fedavg"][S.zero_flow_metric(scope, "epe3d_dyn")] >= got["fedavg"][key]  # moving points move more
    assert got["fedavg"][S.SEEN_EPE3D] != got["fedavg"][S.zero_flow_metric(S.SEEN, "epe3d")]
