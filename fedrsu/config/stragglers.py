"""``fl.stragglers``: the latency profiles of the simulated clock and the straggler policy.

The clock itself, which turns these settings into a round's plan, is :mod:`fedrsu.fl.stragglers`
(FedRSU paper Sec. VI: availability and system heterogeneity of RSUs).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from fedrsu.catalog import check_client_ids
from fedrsu.common.configtools import ConfigError, check_fields, ranged


@dataclass(frozen=True)
class LatencyProfile:
    """One class of client on the simulated clock."""

    step_s: float = ranged("(0, 1e6]", 1.0)  # simulated seconds per local mini-batch (compute speed)
    down_mbps: float = ranged("(0, 1e6]", 100.0)  # download bandwidth
    up_mbps: float = ranged("(0, 1e6]", 50.0)  # upload bandwidth
    availability: float = ranged("[0, 1]", 1.0)  # probability of being reachable in a round
    jitter: float = ranged("[0, 5]", 0.0)  # sigma of a per-round log-normal factor on compute time

    def check(self, key: str) -> None:
        """Validate under the config key ``key`` (a profile's name is known only to its StragglerConfig)."""
        check_fields(self, key)


PRESET_PROFILES: dict[str, LatencyProfile] = {
    "uniform": LatencyProfile(),
    "urban": LatencyProfile(step_s=1.0, down_mbps=200.0, up_mbps=100.0, availability=0.98, jitter=0.1),
    "rural": LatencyProfile(step_s=2.0, down_mbps=20.0, up_mbps=5.0, availability=0.8, jitter=0.3),
}


@dataclass(frozen=True)
class StragglerConfig:
    """``fl.stragglers``: latency profiles per client and the straggler policy."""

    policy: Literal["none", "deadline", "overselect", "partial"] = "none"
    deadline_s: float | None = ranged("(0, 1e9]", None)  # simulated seconds per round (deadline / partial; optional for overselect)
    overselect: float = ranged("[1, 10]", 1.3)  # sampling factor of the overselect policy (FedScale's default)
    min_steps: int = ranged("[1, 1000000]", 1)  # partial: fewer mini-batches than this before the deadline is a drop
    profiles: dict[str, LatencyProfile] = field(default_factory=dict)  # added to / overriding the presets
    assign: dict[str, str] = field(default_factory=dict)  # client id -> profile name
    default_profile: str = "uniform"
    # availability and bandwidth over time: a CSV trace file (fedrsu.fl.traces: per client or per profile, on-line
    # intervals and bandwidth on the simulated clock; on every node, like data.shard_dir) or "rsu", the built-in
    # generator (fibre RSUs almost always on, cellular ones with outages and diurnal uplink congestion); None: the
    # profiles' per-round availability draw and fixed bandwidth
    trace: str | None = None

    def __post_init__(self) -> None:
        check_fields(self, "fl.stragglers")
        for name, prof in self.profiles.items():
            prof.check(f"fl.stragglers.profiles.{name}")
        known = set(PRESET_PROFILES) | set(self.profiles)
        if self.default_profile not in known:
            raise ConfigError("fl.stragglers.default_profile", f"unknown profile '{self.default_profile}'; known: {', '.join(sorted(known))}")
        check_client_ids(tuple(self.assign), "fl.stragglers.assign")
        for cid, name in self.assign.items():
            if name not in known:
                raise ConfigError(f"fl.stragglers.assign.{cid}", f"unknown profile '{name}'; known: {', '.join(sorted(known))}")
        if self.trace is not None and self.trace != "rsu" and not self.trace.endswith(".csv"):
            raise ConfigError("fl.stragglers.trace", f"must be a .csv trace file (fedrsu.fl.traces) or 'rsu' (the "
                              f"built-in generator), got {self.trace!r}")
        if self.policy in ("deadline", "partial") and self.deadline_s is None:
            raise ConfigError("fl.stragglers.deadline_s", f"required by policy '{self.policy}'")

    @property
    def sampling_factor(self) -> float:
        return self.overselect if self.policy == "overselect" else 1.0

    def profile(self, client_id: str) -> LatencyProfile:
        name = self.assign.get(client_id, self.default_profile)
        return self.profiles.get(name) or PRESET_PROFILES[name]
