"""Weights stored once in a round checkpoint.

Every client's state carries the global weights it last received (``last_global``: the
anchor of its personalised evaluation). With full participation these are one model
repeated per client, so a PointPWC-Net ``paper`` checkpoint of 17 clients held 17 copies.
:func:`pool_weights` keeps one copy of each distinct weight set in a pool and leaves a
:class:`WeightRef` in the client states; :func:`expand_weights` puts the weights back.
Weight sets are compared by content (keys, shapes, dtypes, values), not by object identity,
since states arrive from client processes as separate copies.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from fedrsu.common.params import Params

POOLED_KEYS = ("last_global",)  # client-state entries holding received global weights


@dataclass(frozen=True)
class WeightRef:
    """A client state's pointer to weight set ``index`` of the checkpoint's pool."""

    index: int


def same_weights(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> bool:
    if a is b:
        return True
    if a.keys() != b.keys():
        return False
    return all(np.asarray(a[k]).shape == np.asarray(b[k]).shape and np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
               and np.array_equal(a[k], b[k]) for k in a)


def pool_weights(clients: Mapping[str, Any], pool: list[Params] | None = None) -> tuple[dict[str, Any], list[Params]]:
    """Client states with their received weights replaced by references into ``pool`` (returned)."""
    pool = [] if pool is None else pool
    out: dict[str, Any] = {}
    for cid, st in clients.items():
        if not isinstance(st, Mapping):
            out[cid] = st
            continue
        st = dict(st)
        for key in POOLED_KEYS:
            w = st.get(key)
            if isinstance(w, Mapping) and w:
                index = next((i for i, p in enumerate(pool) if same_weights(p, w)), None)
                if index is None:
                    pool.append(w)
                    index = len(pool) - 1
                st[key] = WeightRef(index)
        out[cid] = st
    return out, pool


def expand_weights(clients: Mapping[str, Any], pool: list[Params]) -> dict[str, Any]:
    """The inverse of :func:`pool_weights`: every :class:`WeightRef` replaced by its weights."""
    out: dict[str, Any] = {}
    for cid, st in clients.items():
        if isinstance(st, Mapping):
            st = {k: (pool[v.index] if isinstance(v, WeightRef) else v) for k, v in st.items()}
        out[cid] = st
    return out
