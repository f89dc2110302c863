"""Model weights as plain ``{name: numpy array}`` dicts: what crosses the wire.

Numpy arrays travel through Ray's object store zero-copy (read-only views), so every
function here treats its inputs as immutable and returns new arrays.
"""
from __future__ import annotations

import warnings
import weakref
from typing import Iterable, Mapping

import numpy as np
import torch
from torch import nn

Params = dict[str, np.ndarray]


def get_params(module: nn.Module, keys: Iterable[str] | None = None) -> Params:
    """The module's weights (all of its state dict, or ``keys``) as new host arrays (never views of the module)."""
    state = _state_tensors(module)
    names = list(state) if keys is None else list(keys)
    with torch.no_grad():
        return {k: (t.numpy().copy() if t.device.type == "cpu" else t.cpu().numpy())
                for k, t in zip(names, [state[k] for k in names])}


def set_params(module: nn.Module, params: Mapping[str, np.ndarray]) -> None:
    """Load ``params`` (all or a subset of the state dict) into ``module`` in place.

    The arrays are read, never kept or written (they may be read-only views, as Ray hands them to an actor):
    each is copied once, straight into its tensor (cast to the tensor's dtype where the two differ)."""
    state = _state_tensors(module)
    unknown = set(params) - set(state)
    if unknown:
        state = _state_tensors(module, rebuild=True)  # the module gained entries since it was last read
        unknown = set(params) - set(state)
    if unknown:
        raise KeyError(f"parameters not in the model: {sorted(unknown)[:5]}")
    same, cast = ([], []), []
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")  # only read here
        for k, v in params.items():
            a = np.asarray(v)
            if any(st < 0 for st in a.strides):  # torch views no negative strides
                a = np.ascontiguousarray(a)
            dst, src = state[k], torch.from_numpy(a)  # a view of the array
            if src.dtype == dst.dtype and dst.device.type == "cpu" and src.shape == dst.shape:
                same[0].append(dst)
                same[1].append(src)
            else:
                cast.append((dst, src))
        if same[0]:
            torch._foreach_copy_(*same)  # one call for the common case: host arrays into host tensors of their dtype
        for dst, src in cast:
            dst.copy_(src)  # casts, broadcasts and copies to the device


# module -> (name -> tensor of its state dict, the (owner, slot, name, tensor) entries that check it is current)
_STATE_CACHE: "weakref.WeakKeyDictionary[nn.Module, tuple[dict[str, torch.Tensor], list[tuple]]]" = \
    weakref.WeakKeyDictionary()


def _cacheable(module: nn.Module) -> bool:
    """Whether the module's state dict is its parameters and persistent buffers as they are (no hooks, no extra
    state, no module writing its own entries): then the tensors can be kept between calls."""
    for m in module.modules():
        if (m._state_dict_hooks or m._state_dict_pre_hooks or type(m)._save_to_state_dict is not nn.Module._save_to_state_dict
                or type(m).get_extra_state is not nn.Module.get_extra_state):
            return False
    return True


def _state_tensors(module: nn.Module, rebuild: bool = False) -> dict[str, torch.Tensor]:
    """``module.state_dict(keep_vars=True)``, read once per module: a cached map is used while every tensor in it
    is still the one its module holds (``module.to(...)`` replaces buffers; parameters may be reassigned)."""
    cached = None if rebuild else _STATE_CACHE.get(module)
    if cached is not None and all(getattr(owner, slot).get(name) is t for owner, slot, name, t in cached[1]):
        return cached[0]
    state = module.state_dict(keep_vars=True)
    if not _cacheable(module):
        return state
    owners = {}
    for prefix, m in module.named_modules():
        for slot in ("_parameters", "_buffers"):
            for name in getattr(m, slot):
                owners[f"{prefix}.{name}" if prefix else name] = (m, slot, name)
    checks = [(*owners[k], t) for k, t in state.items() if k in owners]
    if len(checks) != len(state):
        return state  # an entry not held by a module slot: read it afresh each time
    _STATE_CACHE[module] = (state, checks)
    return state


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
