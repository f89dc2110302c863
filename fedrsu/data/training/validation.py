"""A seen client's validation split: ``data.val_share`` of its training pairs, held out of its training.

The split is seeded by (data seed, client) alone, so the pairs a client trains on and the pairs its validation
metrics (``val/seen/*``) are read on are the same in every trial, every algorithm and every process, and never
include a test pair (those come from the client's test shard). What a search tunes on is therefore never what
the reported test metrics are read on (a grid's ``search:``, :mod:`fedrsu.runs.search`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from fedrsu.common.seeding import stable_seed
from fedrsu.data.mapped import PairView
from fedrsu.data.pairs import ScenePair


def validation_indices(n: int, share: float, seed: int, client: str) -> tuple[list[int], list[int]]:
    """(training, validation) indices of ``client``'s ``n`` training pairs: ``round(share * n)`` held out (at least
    one, and at least one left to train on, when ``share`` > 0 and ``n`` >= 2); both in their original order."""
    if share <= 0 or n < 2:
        return list(range(n)), []
    k = min(n - 1, max(1, int(round(share * n))))
    order = np.random.default_rng(stable_seed("val-split", seed, client)).permutation(n)
    return sorted(order[k:].tolist()), sorted(order[:k].tolist())


def split_validation(pairs: Sequence[ScenePair], share: float, seed: int,
                     client: str) -> tuple[Sequence[ScenePair], Sequence[ScenePair]]:
    """``pairs`` (a client's training pairs) as (training, validation) sequences; views: nothing is decoded."""
    train, val = validation_indices(len(pairs), share, seed, client)
    if not val:
        return pairs, []
    return PairView(pairs.__getitem__, train), PairView(pairs.__getitem__, val)
