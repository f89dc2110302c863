"""Which torch device a process trains on (``runtime.device``).

``auto`` takes CUDA when this process sees a GPU (inside a Ray actor: the GPU share Ray
assigned it, through ``CUDA_VISIBLE_DEVICES``), else the CPU; ``cuda`` requires a GPU and
raises :class:`DeviceError` naming the key; ``cpu`` never uses one. Pure: no Ray here.
"""
from __future__ import annotations

import os

import torch

from fedrsu.common.configtools import ConfigError

DEVICES = ("auto", "cpu", "cuda")


class DeviceError(ConfigError):
    """``runtime.device`` asks for a device this process does not have."""


def cuda_available() -> bool:
    return torch.cuda.is_available()


def resolve_device(requested: str = "auto") -> torch.device:
    """The device ``requested`` (``auto``/``cpu``/``cuda``) means in this process."""
    if requested not in DEVICES:
        raise DeviceError("runtime.device", f"must be one of {list(DEVICES)}, got {requested!r}")
    if requested == "cpu":
        return torch.device("cpu")
    if cuda_available():
        return torch.device("cuda", torch.cuda.current_device())
    if requested == "cuda":
        seen = os.environ.get("CUDA_VISIBLE_DEVICES")
        why = "torch was built without CUDA" if torch.version.cuda is None else (
            f"no GPU is visible (CUDA_VISIBLE_DEVICES={seen!r})" if seen is not None else "no GPU is visible")
        raise DeviceError("runtime.device", f"is 'cuda' but {why}; use runtime.device=auto (falls back to the CPU) "
                          "or give the client actors GPUs (runtime.client_gpus)")
    return torch.device("cpu")


def describe(device: torch.device) -> str:
    """``cuda:0 (NVIDIA H100 80GB HBM3)`` or ``cpu``: what a process says it took."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)
