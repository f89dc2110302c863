"""fedrsu.common.params: loading and exporting weights (issue 33's copy-free path) keep their contract."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from fedrsu.common import params as P


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 2))


def _read_only(params: P.Params) -> P.Params:
    for v in params.values():
        v.flags.writeable = False  # as Ray hands arrays to an actor
    return params


def test_set_params_loads_read_only_arrays_and_keeps_no_view_of_them():
    src, dst = _net(), _net()
    with torch.no_grad():
        for p in src.parameters():
            p.add_(1.0)
        src[1].running_mean.fill_(0.5)
    params = _read_only(P.get_params(src))
    P.set_params(dst, params)
    assert all(np.array_equal(v, P.get_params(dst)[k]) for k, v in params.items())
    with torch.no_grad():
        dst[0].weight.add_(1.0)  # training the module leaves the received arrays alone
    assert np.array_equal(params["0.weight"], src[0].weight.detach().numpy())


def test_get_params_returns_new_arrays_not_views_of_the_module():
    net = _net()
    out = P.get_params(net)
    with torch.no_grad():
        net[0].weight.zero_()
    assert np.abs(out["0.weight"]).sum() > 0
    assert list(out) == list(net.state_dict())  # the state dict's keys, in its order


def test_set_params_casts_to_the_tensor_dtype_and_follows_replaced_buffers():
    net = _net()
    P.get_params(net)  # the module's tensors are read (and kept) once
    net.double()  # replaces the buffers: what was kept is stale
    P.set_params(net, {"1.running_mean": np.full(4, 0.25, dtype=np.float32), "0.bias": np.arange(4, dtype=np.float64)})
    assert net[1].running_mean.dtype == torch.float64 and torch.equal(net[1].running_mean, torch.full((4,), 0.25, dtype=torch.float64))
    assert torch.equal(net[0].bias.detach(), torch.arange(4, dtype=torch.float64))
    assert P.get_params(net)["1.running_mean"].dtype == np.float64


def test_set_params_refuses_unknown_names_and_wrong_shapes():
    net = _net()
    with pytest.raises(KeyError, match="not in the model"):
        P.set_params(net, {"nope.weight": np.zeros(1, dtype=np.float32)})
    with pytest.raises(RuntimeError):
        P.set_params(net, {"0.weight": np.zeros((5, 5), dtype=np.float32)})


def test_set_params_reads_arrays_with_negative_strides():
    net = _net()
    w = np.arange(12, dtype=np.float32).reshape(4, 3)[::-1]
    P.set_params(net, {"0.weight": w})
    assert np.array_equal(net[0].weight.detach().numpy(), w)
