"""One contract over every registered algorithm on the tiny FlowNet3D, in-process: two
rounds give finite metrics, a checkpoint round-trips exactly, and the documented
reductions hold."""
import math

import numpy as np
import pytest
import torch

from fedrsu.fl.algorithms import algorithm_entry, algorithm_names, build_algorithm
from fedrsu.sceneflow.model import build_model, initial_params
from fedrsu.config import ConfigError, config_from_dict
from fedrsu.runs.in_process import in_process_experiment

TIMING = ("time/",)


def tiny(algorithm: str, hparams: dict | None = None, rounds: int = 2):
    return config_from_dict({
        "data": {"clients": ["dair_v2x/yizhuang02", "ips300/PC1"], "unseen_clients": ["campus/rsu1"], "num_points": 64},
        "train": {"max_local_steps": 1, "batch_size": 2, "local_epochs": 1.0},
        "eval": {"max_pairs": 1, "batch_size": 1},
        "fl": {"algorithm": algorithm, "hparams": hparams or {}, "rounds": rounds},
    })


def comparable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith(TIMING)}


@pytest.mark.parametrize("name", algorithm_names())
def test_two_rounds_finite_and_checkpoint_round_trips(name):
    cfg = tiny(name)
    exp = in_process_experiment(cfg)
    exp.step()
    ckpt = exp.checkpoint()
    last = exp.step()
    numbers = {k: v for k, v in last.items() if isinstance(v, float)}
    assert numbers and all(math.isfinite(v) for v in numbers.values()), {k: v for k, v in numbers.items() if not math.isfinite(v)}
    assert "seen/epe3d" in last and "unseen/epe3d" in last and "pfl/epe3d_mean" in last
    resumed = in_process_experiment(cfg)
    resumed.restore(ckpt)
    again = resumed.step()
    assert comparable(again) == comparable(last)
    for k, v in exp.state.params.items():
        assert np.array_equal(v, resumed.state.params[k]), k
    assert exp.done and resumed.done


def final_params(name, hparams=None):
    exp = in_process_experiment(tiny(name, hparams))
    exp.run()
    return exp


def assert_same_params(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_fedprox_with_mu_zero_is_fedavg():
    assert_same_params(final_params("fedprox", {"mu": 0.0}).state.params, final_params("fedavg").state.params)


def test_fedavgm_without_momentum_and_unit_lr_is_fedavg():
    assert_same_params(final_params("fedavgm", {"momentum": 0.0, "server_lr": 1.0}).state.params, final_params("fedavg").state.params)


def test_ditto_with_lambda_zero_personal_models_are_local_models():
    ditto, local = final_params("ditto", {"lam": 0.0}), final_params("local")
    d, l_ = ditto.executor.get_client_states(), local.executor.get_client_states()
    for cid in ditto.plan.population:
        assert_same_params(d[cid]["state"]["personal"], l_[cid]["state"]["personal"])


def test_fedadam_server_step_is_torch_adam_on_the_pseudo_gradient():
    cfg = tiny("fedavg", rounds=1)
    exp0 = in_process_experiment(cfg)  # round 0 of FedAvg: the same client work as FedAdam's round 0
    exp0.step()
    w0, mean = initial_params(cfg), exp0.state.params
    adam = in_process_experiment(tiny("fedadam", rounds=1))
    adam.step()
    hp = {h.name: h.default for h in algorithm_entry("fedadam").hparams}
    trainable = {n for n, _ in build_model(cfg).named_parameters()}
    for k in trainable:
        t = torch.tensor(w0[k], requires_grad=True)
        opt = torch.optim.Adam([t], lr=hp["server_lr"], betas=(hp["beta1"], hp["beta2"]), eps=hp["tau"])
        t.grad = torch.from_numpy(w0[k] - mean[k])
        opt.step()
        np.testing.assert_allclose(adam.state.params[k], t.detach().numpy(), rtol=0, atol=1e-7, err_msg=k)


@pytest.mark.parametrize("name", ["fedper", "fedrep"])
def test_flownet_head_stays_on_clients(name):
    exp = final_params(name)
    w0 = initial_params(exp.cfg)
    heads = [k for k in w0 if k.startswith("head.")]
    assert heads
    for k in heads:
        assert np.array_equal(exp.state.params[k], w0[k]), k
    states = exp.executor.get_client_states()
    a, b = (states[c]["state"]["head"] for c in exp.plan.population)
    assert set(a) == set(heads) and any(not np.array_equal(a[k], b[k]) for k in heads)


def test_every_algorithm_names_a_paper_and_rejects_unknown_hparams():
    for name in algorithm_names():
        entry = algorithm_entry(name)
        assert entry.paper and entry.kind in ("gfl", "pfl", "baseline")
        with pytest.raises(ConfigError) as err:
            build_algorithm(name, {"no_such_knob": 1})
        assert err.value.key == "fl.hparams.no_such_knob"


def test_invalid_hparam_values_name_the_key():
    with pytest.raises(ConfigError, match=r"'fl.hparams.mu': must be a finite number in \[0, 1000\], got -1.0") as err:
        build_algorithm("fedprox", {"mu": -1.0})
    assert err.value.key == "fl.hparams.mu"
    for name, hp in (("fedavgm", {"momentum": 1.0}), ("pfedme", {"beta": 0.0}), ("fedadam", {"tau": float("nan")})):
        with pytest.raises(ConfigError) as err:
            build_algorithm(name, hp)
        assert err.value.key == f"fl.hparams.{next(iter(hp))}"
    with pytest.raises(ConfigError) as err:
        build_algorithm("pfedme", {"inner_steps": 2.5})
    assert err.value.key == "fl.hparams.inner_steps"


def test_algorithms_module_lists_hyperparameters(capsys):
    from fedrsu.fl.algorithms.__main__ import main

    main()
    out = capsys.readouterr().out
    for name in ("fedavgm", "scaffold", "fednova", "fedadam", "fedyogi", "feddyn", "ditto", "pfedme", "pfedgraph"):
        assert name in out
    assert "mu = 0.01" in out and "momentum = 0.9" in out
