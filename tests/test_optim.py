"""The local optimizers follow torch.optim's Adam and SGD step by step, without importing torch._dynamo."""
import subprocess
import sys

import pytest
import torch

from fedrsu.config import TrainConfig
from fedrsu.fl.local import torch_optimizer
from fedrsu.common.tuning.optim import SGD, Adam


def _problem(seed: int):
    g = torch.Generator().manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 3))
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    data = [(torch.randn(4, 5, generator=g), torch.randn(4, 3, generator=g)) for _ in range(12)]
    return model, data


def _trajectory(make, frozen_last: bool):
    model, data = _problem(0)
    params = list(model.parameters())
    opt = make(params)
    out = []
    for i, (x, y) in enumerate(data):
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(model(x), y)
        loss.backward()
        if frozen_last and i % 3 == 0:  # a parameter without gradient this step keeps its state
            params[-1].grad = None
        opt.step()
        out.append([p.detach().clone() for p in params])
    return out


CASES = {
    "adam": (lambda ps: Adam(ps, lr=1e-2), lambda ps: torch.optim.Adam(ps, lr=1e-2)),
    "adam_wd_betas": (lambda ps: Adam(ps, lr=3e-3, weight_decay=0.1, betas=(0.8, 0.99), eps=1e-6),
                      lambda ps: torch.optim.Adam(ps, lr=3e-3, weight_decay=0.1, betas=(0.8, 0.99), eps=1e-6)),
    "sgd": (lambda ps: SGD(ps, lr=0.05), lambda ps: torch.optim.SGD(ps, lr=0.05)),
    "sgd_momentum_wd": (lambda ps: SGD(ps, lr=0.05, momentum=0.9, weight_decay=0.01),
                        lambda ps: torch.optim.SGD(ps, lr=0.05, momentum=0.9, weight_decay=0.01)),
}
# what the local loop uses on a GPU (fedrsu.fl.local.torch_optimizer): torch's fused Adam and
# foreach SGD, checked on the CPU against the same references
CASES["adam_fused"] = (lambda ps: Adam(ps, lr=3e-3, weight_decay=0.1), lambda ps: torch_optimizer(ps, TrainConfig(lr=3e-3, weight_decay=0.1)))
CASES["sgd_foreach"] = (lambda ps: SGD(ps, lr=0.05, momentum=0.9),
                        lambda ps: torch_optimizer(ps, TrainConfig(optimizer="sgd", lr=0.05, momentum=0.9)))


@pytest.mark.parametrize("frozen_last", [False, True])
@pytest.mark.parametrize("name", list(CASES))
def test_matches_torch_optim(name, frozen_last):
    ours, theirs = CASES[name]
    a, b = _trajectory(ours, frozen_last), _trajectory(theirs, frozen_last)
    assert len(a) == 12
    start = list(_problem(0)[0].parameters())
    moved = max(float((last - first).abs().max()) for last, first in zip(a[-1], start))
    assert moved > 1e-3  # the trajectory really moves the weights
    for step, (pa, pb) in enumerate(zip(a, b)):
        for x, y in zip(pa, pb):
            torch.testing.assert_close(x, y, rtol=1e-6, atol=1e-7, msg=f"{name}: step {step} differs")


def test_zero_grad_keeps_zeroed_tensors_when_asked():
    p = torch.nn.Parameter(torch.ones(3))
    (p * 2).sum().backward()
    opt = SGD([p], lr=1.0)
    opt.zero_grad(set_to_none=False)
    assert p.grad is not None and float(p.grad.abs().sum()) == 0.0
    opt.zero_grad()
    assert p.grad is None


def test_local_training_never_imports_the_compiler_stack():
    """A client's local round (model, loss, optimizer, gradient clipping) leaves torch._dynamo unimported."""
    code = (
        "import sys, numpy as np, torch\n"
        "from fedrsu.sceneflow.backbones import build_backbone\n"
        "from fedrsu.config import TrainConfig, LossConfig\n"
        "from fedrsu.fl.local import make_optimizer\n"
        "from fedrsu.sceneflow.losses import self_supervised_loss\n"
        "m = build_backbone('flowstep3d', 'tiny')\n"
        "opt = make_optimizer(list(m.parameters()), TrainConfig(grad_clip=1.0))\n"
        "pc1 = torch.randn(1, 128, 3); pc2 = pc1 + 0.1\n"
        "loss, _ = self_supervised_loss(pc1, pc2, m(pc1, pc2), LossConfig())\n"
        "opt.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(list(m.parameters()), 1.0); opt.step()\n"
        "print('dynamo' if 'torch._dynamo' in sys.modules else 'clean')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "clean"
