"""Backbones: published sizes, the forward contract, gradient flow, heads, the registry, overfitting."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from fedrsu.sceneflow.backbones import backbone_names, backbone_spec, build_backbone, count_parameters
from fedrsu.sceneflow.backbones.__main__ import rows
from fedrsu.config import LossConfig
from fedrsu.common.configtools import ConfigError
from fedrsu.sceneflow.losses import self_supervised_loss
from single_thread import one_torch_thread  # noqa: F401  (autouse fixture)

ALL = [(name, preset) for name in backbone_names() for preset in backbone_spec(name).presets]
PUBLISHED = {"flowstep3d": 689_239, "pointpwc": 7_722_284, "flownet3d": 1_230_595}  # the reference sizes


def _pair(n: int, b: int = 2, seed: int = 0):
    rng = np.random.default_rng(seed)
    pc1 = rng.uniform(-8, 8, (b, n, 3)).astype(np.float32)
    pc1[..., 2] *= 0.2
    pc2 = pc1 + np.array([0.4, -0.1, 0.0], np.float32)
    return torch.from_numpy(pc1), torch.from_numpy(rng.permutation(pc2, axis=1))


def test_the_three_paper_backbones_are_registered():
    assert set(PUBLISHED) <= set(backbone_names())


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_paper_preset_has_the_published_parameter_count(name):
    n = count_parameters(build_backbone(name, "paper"))
    assert abs(n - PUBLISHED[name]) / PUBLISHED[name] < 0.01
    assert backbone_spec(name).published_parameters == PUBLISHED[name]
    assert count_parameters(build_backbone(name, "tiny")) < n / 10


@pytest.mark.parametrize("name,preset", ALL)
def test_forward_contract_and_reproducible_evaluation(name, preset):
    torch.manual_seed(0)
    model = build_backbone(name, preset)
    pc1, pc2 = _pair(320 if preset == "paper" else 256)
    flows = model(pc1, pc2)
    assert isinstance(flows, list) and flows
    assert all(f.shape == pc1.shape and f.dtype == torch.float32 and torch.isfinite(f).all() for f in flows)
    model.eval()
    with torch.no_grad():
        a, b = model(pc1, pc2)[-1], model(pc1, pc2)[-1]
    assert torch.equal(a, b)
    assert a.abs().sum() > 0


@pytest.mark.parametrize("name", backbone_names())
def test_every_parameter_receives_a_gradient(name):
    torch.manual_seed(1)
    model = build_backbone(name, "tiny")
    pc1, pc2 = _pair(256)
    loss, _ = self_supervised_loss(pc1, pc2, model(pc1, pc2), LossConfig())
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    zero = [n for n, p in model.named_parameters() if float(p.grad.abs().sum()) == 0.0]
    assert len(zero) <= 1, zero  # at most an unlucky dead unit


@pytest.mark.parametrize("name", backbone_names())
def test_head_prefixes_name_a_proper_subset_of_the_parameters(name):
    model = build_backbone(name, "tiny")
    prefixes = tuple(model.head_prefixes)
    names = [n for n, _ in model.named_parameters()]
    head = [n for n in names if n.startswith(prefixes)]
    assert prefixes and head and len(head) < len(names)
    if name == "flowstep3d":
        assert prefixes == ("flow_regressor.",)


def test_flowstep3d_returns_one_prediction_per_iteration_and_refines():
    model = build_backbone("flowstep3d", "tiny", iters=3)
    pc1, pc2 = _pair(256)
    flows = model(pc1, pc2)
    assert len(flows) == 3
    assert not torch.equal(flows[0], flows[-1])


def test_bad_builder_options_name_the_config_key():
    with pytest.raises(ConfigError) as err:
        build_backbone("flowstep3d", "tiny", sampling="grid")
    assert err.value.key == "model.options" and "sampling" in str(err.value)
    with pytest.raises(ConfigError) as err:
        build_backbone("flownet3d", "tiny", depth=3)
    assert err.value.key == "model.options"


def test_cli_lists_every_backbone_and_preset_with_its_count():
    table = {(r.backbone, r.preset): r for r in rows()}
    assert set(table) == set(ALL)
    assert table[("flowstep3d", "paper")].parameters == count_parameters(build_backbone("flowstep3d", "paper"))
    out = subprocess.run([sys.executable, "-m", "fedrsu.sceneflow.backbones"], capture_output=True, text=True, check=True).stdout
    for name, preset in ALL:
        assert any(line.split()[:2] == [name, preset] for line in out.splitlines())
    assert "688,215" in out and "7,719,340" in out and "1,230,595" in out


@pytest.mark.parametrize("name", backbone_names())
def test_a_tiny_model_overfits_one_pair(name):
    torch.manual_seed(0)
    model = build_backbone(name, "tiny")
    pc1, pc2 = _pair(256, b=1, seed=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    cfg = LossConfig()
    losses = []
    for _ in range(50):
        loss, _ = self_supervised_loss(pc1, pc2, model(pc1, pc2), cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-5:]) < 0.5 * losses[0], losses[::10]
