"""``fl.async``: asynchronous FL on the simulated clock (``fl.mode: async``).

FedBuff (Nguyen et al., AISTATS 2022): clients train concurrently on the global model version they
started from; the server steps once ``buffer_size`` updates have arrived, each update's change from
its own starting version weighted by a staleness function of how many server steps it missed.
``buffer_size: 1`` is FedAsync (Xie et al., 2019) in this delta form. The staleness functions are
FedAsync's: ``constant`` 1; ``polynomial`` (1 + s)^-a; ``hinge`` 1 for s <= b, else 1 / (a (s - b) + 1);
and FedBuff's / FedScale's ``sqrt`` 1 / sqrt(1 + s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from fedrsu.common.configtools import check_fields, ranged


@dataclass(frozen=True)
class AsyncConfig:
    buffer_size: int = ranged("[1, 100000]", 10)  # K: updates per server step (1: FedAsync)
    concurrency: int = ranged("[1, 1000000]", 10)  # clients training at once on the simulated clock
    max_staleness: int | None = ranged("[0, 1000000]", None)  # an update that missed more server steps is dropped
    staleness: Literal["constant", "polynomial", "hinge", "sqrt"] = "constant"
    staleness_a: float = ranged("[0, 100]", 0.5)  # polynomial's exponent; hinge's slope
    staleness_b: float = ranged("[0, 1000000]", 4.0)  # hinge: the staleness still weighted 1
    server_lr: float = ranged("(0, 100]", 1.0)  # the server step: global + server_lr * (buffer's mean - global)

    def __post_init__(self) -> None:
        check_fields(self, "fl.async")

    def weight(self, staleness: int) -> float:
        """The staleness function at ``staleness`` server steps (1 at 0 for every function)."""
        s = float(staleness)
        if self.staleness == "polynomial":
            return (1.0 + s) ** -self.staleness_a
        if self.staleness == "hinge":
            return 1.0 if s <= self.staleness_b else 1.0 / (self.staleness_a * (s - self.staleness_b) + 1.0)
        if self.staleness == "sqrt":
            return 1.0 / math.sqrt(1.0 + s)
        return 1.0
