"""Device-aware training without a GPU: runtime.device resolution, mixed precision on the CPU for
every algorithm, hooks that follow the model's device, and checkpoints that pool the weights."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from fedrsu.fl.algorithm import ClientContext, sq_distance
from fedrsu.fl.algorithms import algorithm_names
from fedrsu.fl.checkpoint_weights import WeightRef, expand_weights, pool_weights
from fedrsu.config import ConfigError, TrainConfig
from fedrsu.common.device import DeviceError, resolve_device
from fedrsu.runs.in_process import in_process_experiment
from fedrsu.common.precision import LossScaler, autocast
from fedrsu.rsu.client import RSUClient
from fedrsu.fl.plan import ClientSpec
from tests.conftest import tiny_config


def test_auto_takes_the_cpu_without_cuda_and_cuda_is_a_clear_error():
    assert resolve_device("cpu") == torch.device("cpu")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(DeviceError, match="runtime.device.*'cuda'.*runtime.device=auto"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="runtime.device"):
        resolve_device("gpu")


def test_a_client_asked_for_cuda_refuses_to_start_and_names_the_key():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    cfg = tiny_config(runtime={"device": "cuda"}, data={"clients": ["ips300/PC1"], "unseen_clients": []})
    with pytest.raises(DeviceError, match="runtime.device"):
        RSUClient(ClientSpec("ips300/PC1", ("ips300/PC1",), "ips300/PC1"), cfg)


def test_config_rejects_gpus_with_the_cpu_device():
    with pytest.raises(ConfigError, match="runtime.client_gpus"):
        tiny_config(runtime={"device": "cpu", "client_gpus": 0.5})
    with pytest.raises(ConfigError, match="train.precision"):
        tiny_config(train={"precision": "fp8"})


def _one_round(algorithm: str, precision: str) -> dict:
    cfg = tiny_config(fl={"algorithm": algorithm, "rounds": 1}, train={"precision": precision, "max_local_steps": 1, "batch_size": 2},
                      data={"clients": ["dair_v2x/yizhuang02", "ips300/PC1"], "unseen_clients": [], "num_points": 128},
                      eval={"max_pairs": 1})
    exp = in_process_experiment(cfg)
    try:
        before = {k: v.copy() for k, v in exp.state.params.items()}
        metrics = exp.run()[-1]
        moved = max(float(np.abs(exp.state.params[k] - before[k]).max()) for k in before if before[k].dtype.kind == "f")
    finally:
        exp.close()
    return {**metrics, "moved": moved}


@pytest.mark.parametrize("algorithm", algorithm_names())
def test_every_algorithm_runs_a_bf16_round_on_the_cpu(algorithm):
    m = _one_round(algorithm, "bf16")
    assert np.isfinite(m["train/loss"]), m
    if algorithm not in ("local",):  # Local trains but keeps no global model
        assert m["moved"] > 0, f"{algorithm}: the bf16 round left the global weights unchanged"


def test_bf16_really_runs_the_forward_in_bf16_and_the_loss_in_fp32():
    cfg = tiny_config(data={"clients": ["ips300/PC1"], "unseen_clients": [], "num_points": 128})
    client = RSUClient(ClientSpec("ips300/PC1", ("ips300/PC1",), None), cfg)
    batch = next(iter(client.task.epoch(2, np.random.default_rng(0))))
    seen = []
    handles = [m.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype) if torch.is_tensor(out) else None)
               for m in client.model.modules()]
    with autocast(torch.device("cpu"), "bf16"):
        loss_bf16, _ = client.task.loss(client.model, batch)
    for h in handles:
        h.remove()
    loss_fp32, _ = client.task.loss(client.model, batch)
    assert torch.bfloat16 in seen, seen
    assert loss_bf16.dtype == torch.float32
    assert float(loss_bf16) != float(loss_fp32)
    assert abs(float(loss_bf16) - float(loss_fp32)) < 0.05 * abs(float(loss_fp32))


def test_fp16_scaler_skips_an_overflowing_step_and_keeps_the_weights():
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    scaler = LossScaler(torch.device("cpu"), "fp16")
    w = model.weight.detach().clone()
    scaler.backward((model(torch.ones(1, 3)) * 1e36).sum())  # x 65536 (the initial scale) overflows float32
    scaler.unscale(opt)
    assert not scaler.step(opt)
    assert torch.equal(model.weight, w)
    assert scaler.scale < 65536.0
    assert LossScaler(torch.device("cpu"), "bf16").step(opt)  # pass-through


def test_fp16_round_trains():
    m = _one_round("fedavg", "fp16")
    assert np.isfinite(m["train/loss"])


def test_hooks_build_their_tensors_on_the_models_device():
    """The anchor of FedProx/Ditto/pFedMe/FedDyn and SCAFFOLD's correction follow the model:
    checked on the meta device, which needs no GPU but is as foreign to the CPU as CUDA is."""
    model = torch.nn.Linear(4, 2).to("meta")
    params = {k: np.zeros(tuple(v.shape), np.float32) for k, v in model.state_dict().items()}
    ctx = ClientContext("c", 0, model, params, {}, {})
    assert {t.device.type for t in ctx.anchor().values()} == {"meta"}
    assert {t.device.type for t in ctx.tensors({"weight": 0.0}).values()} == {"meta"}
    assert sq_distance(model, {}).device.type == "meta"


def test_the_loop_trains_where_the_model_is_with_the_torch_optimizer_there():
    from fedrsu.fl.algorithm import model_device
    from fedrsu.fl.local import make_optimizer
    from fedrsu.common.tuning.optim import Adam

    model = torch.nn.Linear(2, 2)
    assert model_device(model) == torch.device("cpu")
    assert isinstance(make_optimizer(list(model.parameters()), TrainConfig(), torch.device("cpu")), Adam)


def test_a_fedavg_checkpoint_holds_the_received_weights_once_and_restores():
    cfg = tiny_config(fl={"algorithm": "fedavg", "rounds": 2}, train={"max_local_steps": 1},
                      data={"clients": ["dair_v2x/yizhuang02", "dair_v2x/yizhuang06", "ips300/PC1"], "unseen_clients": []},
                      eval={"max_pairs": 1})
    exp = in_process_experiment(cfg)
    try:
        exp.step()
        ckpt = exp.checkpoint()
        trained = [c for c, st in ckpt["clients"].items() if st and st.get("last_global") is not None]
        assert len(trained) == 3
        assert all(isinstance(ckpt["clients"][c]["last_global"], WeightRef) for c in trained)
        assert len(ckpt["weight_pool"]) == 1  # one copy for the three clients
        model_bytes = sum(v.nbytes for v in ckpt["params"].values())
        assert len(pickle.dumps(ckpt)) < 2.5 * model_bytes + 200_000  # server weights + one pooled copy
        exp.restore(ckpt)
        after = exp.executor.get_client_states()
        for c in trained:
            lg = after[c]["last_global"]
            assert all(np.array_equal(lg[k], ckpt["weight_pool"][0][k]) for k in lg)
    finally:
        exp.close()


def test_pooling_keeps_distinct_weights_apart_and_round_trips():
    a = {"w": np.arange(4, dtype=np.float32)}
    b = {"w": np.arange(4, dtype=np.float32) + 1}
    states = {"x": {"last_global": a, "state": {}}, "y": {"last_global": {"w": a["w"].copy()}}, "z": {"last_global": b},
              "e": None, "n": {"last_global": None}}
    pooled, pool = pool_weights(states)
    assert len(pool) == 2 and pooled["x"]["last_global"] == pooled["y"]["last_global"] != pooled["z"]["last_global"]
    back = expand_weights(pooled, pool)
    assert np.array_equal(back["z"]["last_global"]["w"], b["w"]) and back["e"] is None and back["n"]["last_global"] is None
