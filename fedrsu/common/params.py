"""Model weights as plain ``{name: numpy array}`` dicts: what crosses the wire.

Numpy arrays travel through Ray's object store zero-copy (read-only views), so every
function here treats its inputs as immutable and returns new arrays.
"""
from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import torch
from torch import nn

Params = dict[str, np.ndarray]


def get_params(module: nn.Module, keys: Iterable[str] | None = None) -> Params:
    state = module.state_dict()
    names = state.keys() if keys is None else keys
    return {k: state[k].detach().cpu().numpy().copy() for k in names}


def set_params(module: nn.Module, params: Mapping[str, np.ndarray]) -> None:
    """Load ``params`` (all or a subset of the state dict) into ``module`` in place."""
    state = module.state_dict()
    unknown = set(params) - set(state)
    if unknown:
        raise KeyError(f"parameters not in the model: {sorted(unknown)[:5]}")
    with torch.no_grad():
        for k, v in params.items():
            state[k].copy_(torch.from_numpy(np.array(v, copy=True)).to(state[k].dtype))


def trainable_keys(module: nn.Module) -> list[str]:
    return [n for n, _ in module.named_parameters()]


def is_float(a: np.ndarray) -> bool:
    return np.issubdtype(a.dtype, np.floating)


def weighted_average(items: list[Mapping[str, np.ndarray]], weights: list[float]) -> Params:
    """Weighted mean per key over the items that carry that key (float64 accumulation).

    Integer buffers (BatchNorm's ``num_batches_tracked``) are averaged and rounded.
    """
    if not items:
        raise ValueError("weighted_average of no items")
    if len(items) != len(weights):
        raise ValueError("one weight per item is required")
    keys: list[str] = []
    for it in items:
        keys.extend(k for k in it if k not in keys)
    out: Params = {}
    for k in keys:
        pairs = [(it[k], w) for it, w in zip(items, weights) if k in it]
        total = float(sum(w for _, w in pairs))
        if total <= 0:
            raise ValueError(f"weights of '{k}' sum to {total}")
        acc = np.zeros(pairs[0][0].shape, dtype=np.float64)
        for a, w in pairs:
            acc += np.asarray(a, dtype=np.float64) * (w / total)
        ref = pairs[0][0]
        out[k] = acc.astype(ref.dtype) if is_float(ref) else np.rint(acc).astype(ref.dtype)
    return out


def subtract(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> Params:
    return {k: a[k] - b[k] for k in a if k in b and is_float(a[k])}


def add(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], scale: float = 1.0) -> Params:
    return {k: (a[k] + scale * b[k]).astype(a[k].dtype) if k in b else np.array(a[k]) for k in a}


def zeros_like(p: Mapping[str, np.ndarray]) -> Params:
    return {k: np.zeros_like(v) for k, v in p.items() if is_float(v)}


def nbytes(p: Mapping[str, np.ndarray] | None) -> int:
    return 0 if p is None else int(sum(v.nbytes for v in p.values()))


def flat(p: Mapping[str, np.ndarray], keys: Iterable[str] | None = None) -> np.ndarray:
    names = list(p) if keys is None else list(keys)
    return np.concatenate([np.asarray(p[k], dtype=np.float64).ravel() for k in names]) if names else np.zeros(0)
