"""Mixed precision of local training (``train.precision``): fp32, bf16 or fp16.

bf16 and fp16 run the model's forward pass under ``torch.autocast`` (matrix products and
convolutions in half precision); weights, gradients, optimizer state, the neighbour
searches (:mod:`fedrsu.sceneflow.ops` computes distances in float32) and the loss stay float32. fp16's
narrow range needs loss scaling: ``torch.amp.GradScaler`` scales the loss before backward,
unscales the gradients before any hook reads them (SCAFFOLD's correction, clipping) and skips
an optimizer step whose gradients overflowed. bf16 has fp32's range and needs no scaler.
Both run on CPU and CUDA, so the CPU test suite exercises the same code path as a GPU.
"""
from __future__ import annotations

import contextlib
from typing import Any, ContextManager

import torch

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def autocast(device: torch.device, precision: str) -> ContextManager[Any]:
    """The forward pass's autocast context for ``precision`` on ``device`` (none for fp32)."""
    if precision not in PRECISIONS:
        raise ValueError(f"train.precision must be one of {list(PRECISIONS)}, got {precision!r}")
    dtype = PRECISIONS[precision]
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


class LossScaler:
    """Loss scaling for fp16 (``torch.amp.GradScaler``); a pass-through for fp32 and bf16.

    Use per step: ``backward(loss)``, ``unscale(opt)`` before reading gradients, ``step(opt)``
    (False when the step was skipped for an overflow), then ``update()``.
    """

    def __init__(self, device: torch.device, precision: str):
        self.enabled = precision == "fp16"
        self._scaler = torch.amp.GradScaler(device.type) if self.enabled else None

    def backward(self, loss: torch.Tensor) -> None:
        (self._scaler.scale(loss) if self.enabled else loss).backward()

    def unscale(self, optimizer: Any) -> None:
        if self.enabled:
            self._scaler.unscale_(optimizer)

    def step(self, optimizer: Any) -> bool:
        if not self.enabled:
            optimizer.step()
            return True
        before = self._scaler.get_scale()
        self._scaler.step(optimizer)
        self._scaler.update()
        return self._scaler.get_scale() >= before

    @property
    def scale(self) -> float:
        return self._scaler.get_scale() if self.enabled else 1.0
