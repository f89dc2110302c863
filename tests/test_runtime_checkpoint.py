"""Round checkpoints on disk, their config check, and resource planning (no Ray needed)."""
import json

import numpy as np
import pytest
import torch

from fedrsu.config import ConfigError
from fedrsu.fl.experiment import CheckpointError
from fedrsu.runs.in_process import in_process_experiment

from conftest import tiny_config

CLIENTS = ["dair_v2x/yizhuang02", "ips300/PC1"]


def small(**fl):
    return tiny_config(data={"clients": CLIENTS, "unseen_clients": [], "num_points": 64},
                       train={"max_local_steps": 1, "batch_size": 2}, eval={"max_pairs": 1, "batch_size": 1},
                       fl={"algorithm": "scaffold", "rounds": 3, **fl})


def test_checkpoint_on_disk_resumes_exactly_and_restores_rng(tmp_path):
    from actors.checkpoint_store import load_checkpoint, save_checkpoint

    cfg = small()
    full = in_process_experiment(cfg)
    full.run()
    exp = in_process_experiment(cfg)
    exp.step()
    state = exp.checkpoint()
    save_checkpoint(tmp_path, state, {"mlflow_run_id": "abc"})
    assert json.loads((tmp_path / "meta.json").read_text()) == {"mlflow_run_id": "abc", "round": 1}
    torch.manual_seed(123)  # the restore must bring the checkpoint's RNG state back
    stored = load_checkpoint(tmp_path)
    resumed = in_process_experiment(cfg)
    resumed.restore(stored.state)
    assert torch.equal(torch.get_rng_state(), state["rng"]["torch"])
    assert stored.state["broadcast"] and all(st["state"] for st in stored.state["clients"].values())  # SCAFFOLD c, c_i
    resumed.run()
    assert [h["round"] for h in resumed.history] == [0, 1, 2]
    for k, v in full.state.params.items():
        assert np.array_equal(resumed.state.params[k], v), k


def test_a_checkpoint_of_another_config_is_refused_naming_the_keys(tmp_path):
    from actors.checkpoint_store import load_checkpoint, save_checkpoint

    exp = in_process_experiment(small())
    exp.step()
    state = exp.checkpoint()
    with pytest.raises(CheckpointError, match="differing keys: fl.algorithm, fl.hparams.mu"):
        in_process_experiment(small(algorithm="fedprox", hparams={"mu": 0.1})).restore(state)
    in_process_experiment(small(rounds=5)).restore(state)  # more rounds, other runtime settings: a resume
    in_process_experiment(tiny_config(**{**{"runtime": {"round_timeout_s": 9.0}}}).with_overrides(
        {"data.clients": CLIENTS, "data.unseen_clients": [], "data.num_points": 64, "train.max_local_steps": 1,
         "eval.max_pairs": 1, "eval.batch_size": 1, "fl.algorithm": "scaffold", "fl.rounds": 3})).restore(state)
    with pytest.raises(CheckpointError, match="state.pkl: missing"):
        load_checkpoint(tmp_path)
    save_checkpoint(tmp_path, state, {})
    (tmp_path / "meta.json").write_text(json.dumps({"round": 7}))
    with pytest.raises(CheckpointError, match="disagree on the round"):
        load_checkpoint(tmp_path)


def test_resources_that_can_never_be_placed_are_errors_before_anything_starts():
    from actors.resources import ResourceError, derive_resources

    with pytest.raises(ResourceError, match=r"do not fit into nodes with \[1.0, 1.0\] CPUs \(room for 2 clients\)"):
        derive_resources(tiny_config(runtime={"client_cpus": 0.6}), 3, [1.0, 1.0])
    with pytest.raises(ConfigError, match="largest node has 1"):
        derive_resources(tiny_config(runtime={"client_cpus": 1.5}), 1, [1.0, 1.0])
    # the automatic share packs: 4 clients of 1 CPU next to the server on nodes of 1, 2 and 2 CPUs
    res = derive_resources(tiny_config(runtime={"placement": "spread"}), 4, [1.0, 2.0, 2.0])
    assert res.client_cpus == 1.0 and res.strategy == "SPREAD"
    assert derive_resources(tiny_config(), 21, [2.0]).client_cpus == pytest.approx(0.09)
    with pytest.raises(ConfigError, match="runtime.inject.crash"):
        tiny_config(runtime={"inject": {"crash": {"nowhere/rsu": [1]}}})


def test_round_record_logs_bytes_per_client():
    exp = in_process_experiment(small(algorithm="fedavg", rounds=1))
    m = exp.step()
    rec = exp.last_record
    assert set(rec.client_bytes_down) == set(rec.client_bytes_up) == set(CLIENTS)
    assert sum(rec.client_bytes_down.values()) == rec.bytes_down and sum(rec.client_bytes_up.values()) == rec.bytes_up
    assert m[f"comm/client/{CLIENTS[0]}/bytes_up"] == rec.client_bytes_up[CLIENTS[0]] > 0
