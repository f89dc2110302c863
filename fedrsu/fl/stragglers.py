"""Simulated stragglers on a simulated clock: pure, seeded, the same for every executor.

Each client has a latency profile (compute time per mini-batch, down/up bandwidth,
availability per round, compute jitter), e.g. urban RSUs on fibre versus rural RSUs on a
cellular link (FedRSU paper Sec. VI, availability and system heterogeneity). Before a
round trains, :func:`plan_round` computes every sampled client's finishing time

    t = bytes_down / down + steps * step_s * jitter + bytes_up / up

and applies a policy, as FedScale's analytic pre-filter does (Lai et al., OSDI 2021), so
dropped clients are never trained:

- ``none``: everyone available trains fully (times are only recorded);
- ``deadline``: clients finishing after ``deadline_s`` are dropped;
- ``overselect``: ``ceil(K * overselect)`` clients are sampled, the first K to finish are kept
  (and the deadline, if set, still applies);
- ``partial``: clients that would miss the deadline do the mini-batches that fit before it
  (at least ``min_steps``), so slow RSUs contribute partial work that FedNova normalises
  (Wang et al., NeurIPS 2020).

Unavailable clients (a per-round Bernoulli draw of ``availability`` from (seed, round,
client)) are dropped under every policy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from fedrsu.common.seeding import stable_seed
from fedrsu.config.stragglers import StragglerConfig
from fedrsu.fl.traces import TraceBook


@dataclass(frozen=True)
class ClientTiming:
    available: bool
    down_s: float
    compute_s: float  # full local work
    up_s: float
    step_s: float  # this round's seconds per mini-batch (jitter applied)
    online_s: float = math.inf  # how long it stays on line after the round starts (fl.stragglers.trace)

    @property
    def total_s(self) -> float:
        return self.down_s + self.compute_s + self.up_s


@dataclass
class RoundPlan:
    """Who trains (and with which mini-batch budget), who is dropped and why, when each arrives."""

    train: dict[str, int | None] = field(default_factory=dict)  # client -> max mini-batches (None: full work)
    dropped: dict[str, str] = field(default_factory=dict)
    arrival_s: dict[str, float] = field(default_factory=dict)  # simulated finishing time of trained clients
    duration_s: float = 0.0  # simulated length of the round

    @property
    def partial(self) -> dict[str, int]:
        return {c: s for c, s in self.train.items() if s is not None}


def client_timing(cfg: StragglerConfig, seed: int, round_idx: int, client_id: str, steps: int,
                  bytes_down: int, bytes_up: int, clock_s: float = 0.0, trace: TraceBook | None = None) -> ClientTiming:
    """The simulated timing of one client in one round: a function of (seed, round, client), and with a ``trace``
    of the round's start ``clock_s`` (on line or not, the bandwidth then, how long it stays on line)."""
    prof = cfg.profile(client_id)
    rng = np.random.default_rng(stable_seed("straggler", seed, round_idx, client_id))
    available = bool(rng.random() < prof.availability) if prof.availability < 1 else True
    factor = float(np.exp(prof.jitter * rng.standard_normal())) if prof.jitter > 0 else 1.0
    step_s = prof.step_s * factor
    down, up, online_s = prof.down_mbps, prof.up_mbps, math.inf
    if trace is not None:
        until = trace.online_until(client_id, clock_s)
        if trace.has_availability(client_id):
            available = until is not None
        online_s = math.inf if until is None else until - clock_s
        down, up = trace.mbps(client_id, "down_mbps", clock_s), trace.mbps(client_id, "up_mbps", clock_s)
    return ClientTiming(available, bytes_down * 8 / (down * 1e6), steps * step_s, bytes_up * 8 / (up * 1e6), step_s,
                        online_s)


def plan_round(cfg: StragglerConfig, seed: int, round_idx: int, sampled: list[str], steps: Mapping[str, int],
               bytes_down: Mapping[str, int], bytes_up: Mapping[str, int], keep: int, clock_s: float = 0.0,
               trace: TraceBook | None = None) -> RoundPlan:
    """Apply the straggler policy to the sampled clients of one round (``keep``: K of overselect); with a
    ``trace``, at the round's start ``clock_s`` (a client off line then is unavailable; one that would go off
    line before it finishes is dropped)."""
    plan = RoundPlan()
    timings = {c: client_timing(cfg, seed, round_idx, c, steps[c], bytes_down[c], bytes_up[c], clock_s, trace)
               for c in sampled}
    ready = []
    for c in sampled:
        if not timings[c].available:
            plan.dropped[c] = f"unavailable in round {round_idx}" + (" (off line in the trace)" if trace else "")
        else:
            ready.append(c)
    if cfg.policy == "overselect":
        ranked = sorted(ready, key=lambda c: (timings[c].total_s, sampled.index(c)))
        for c in ranked[keep:]:
            plan.dropped[c] = f"over-selected: not among the first {keep} to finish ({timings[c].total_s:.2f} s)"
        ready = [c for c in ready if c in set(ranked[:keep])]
    deadline = cfg.deadline_s
    late = False  # someone was dropped for the deadline: the round lasts until it
    for c in ready:
        t = timings[c]
        if deadline is None or t.total_s <= deadline:
            plan.train[c], plan.arrival_s[c] = None, t.total_s
            continue
        fit = math.floor((deadline - t.down_s - t.up_s) / t.step_s + 1e-9)
        if cfg.policy == "partial" and fit >= cfg.min_steps:
            plan.train[c] = min(fit, steps[c])
            plan.arrival_s[c] = t.down_s + plan.train[c] * t.step_s + t.up_s
            continue
        late = True
        plan.dropped[c] = (f"partial work: {max(fit, 0)} mini-batches fit before the {deadline:g} s deadline (< {cfg.min_steps})"
                           if cfg.policy == "partial" else f"past deadline: would finish at {t.total_s:.2f} s > {deadline:g} s")
    for c in [c for c in plan.train if plan.arrival_s[c] > timings[c].online_s]:  # off line before it finishes
        del plan.train[c]
        plan.dropped[c] = (f"off line after {timings[c].online_s:.1f} s of the round, before it would finish "
                           f"({plan.arrival_s.pop(c):.1f} s)")
    plan.duration_s = max([*plan.arrival_s.values(), deadline if late and deadline else 0.0], default=0.0)
    return plan
