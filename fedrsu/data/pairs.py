"""One scene-flow training/evaluation pair, as held by an RSU client."""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


@dataclass
class ScenePair:
    """Two consecutive LiDAR frames of one sensor and their optional labels.

    ``pc1``/``pc2`` are (n, 3) float32 xyz. ``flow`` is the ground-truth flow of pc1
    (evaluation splits only). ``tracked1``/``tracked2`` mark points inside tracked boxes
    (the reference's ``mask{1,2}_tracks_flow`` as boolean masks). ``static_prob`` is the
    paper's per-point static probability s = exp(-alpha |f_opt|) from camera optical flow,
    meaningful where ``static_valid`` is true. ``labels1`` is an optional per-point class id
    of pc1 (see :data:`fedrsu.data.sim.synthetic.CLASS_NAMES`). ``ray1``/``ray2`` optionally give
    each point's beam index, numbered alike in both frames (a fixed sensor's consecutive sweeps
    fire the same rays): sampling then keeps the same rays in both clouds
    (:func:`fedrsu.data.training.batching.sample_pair`).
    """

    pair_id: str
    pc1: np.ndarray
    pc2: np.ndarray
    flow: np.ndarray | None = None
    tracked1: np.ndarray | None = None
    tracked2: np.ndarray | None = None
    static_prob: np.ndarray | None = None
    static_valid: np.ndarray | None = None
    labels1: np.ndarray | None = None
    ray1: np.ndarray | None = None
    ray2: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def has_gt(self) -> bool:
        return self.flow is not None

    def array_fields(self) -> dict[str, np.ndarray | None]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("pair_id", "meta")}
