"""``fl.privacy``: client-level differential privacy and secure aggregation, as configuration.

Frozen dataclasses like every other section (:mod:`fedrsu.config`): numbers declare their
interval with :func:`~fedrsu.common.configtools.ranged`, bad values raise :class:`ConfigError`
naming the dotted key, and every field is a dotted key a sweep can use as a grid axis
(``fl.privacy.dp.noise_multiplier: [0.5, 1.0]``). Which algorithms may use it is checked
where the algorithm is known (:func:`fedrsu.fl.privacy.check_algorithm`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from fedrsu.common.configtools import ConfigError, check_fields, ranged

DP_MODES = ("off", "central", "local")


@dataclass(frozen=True)
class DPConfig:
    """``fl.privacy.dp``: client-level DP of the round's aggregate.

    ``central`` is DP-FedAvg (McMahan et al., ICLR 2018): each client's update is clipped to
    L2 norm ``clip_norm`` and the server adds N(0, (noise_multiplier * C)^2) to the sum, which is
    divided by the fixed expected number of clients. ``local``: each client adds that noise to
    its own clipped update before it leaves. ``buffer_clip_norm``: clip the buffers' part of an update
    (BatchNorm's running statistics, whose change in a round is 100-400x the parameters' in FlowNet3D
    ``tiny``) to its own norm, each part noised at its own scale (two Gaussians in the accountant);
    None: one clip over everything. ``adaptive_clip`` (central only) moves C towards
    the ``target_quantile`` of the update norms (Andrew et al., NeurIPS 2021), from a noisy
    count of unclipped updates (std ``count_noise_std``; None: expected clients / 20, the
    paper's choice). ``target_epsilon``: with ``on_target: derive_noise`` the noise multiplier
    is derived so that epsilon after ``fl.rounds`` rounds is the target; with ``stop`` the run
    stops before a round that would exceed it. ``seeded_noise``: draw the noise from the run
    seed (reproducible, for experiments; NOT private, the seed is in the config).
    """

    mode: Literal["off", "central", "local"] = "off"
    clip_norm: float = ranged("(0, 1e9]", 1.0)
    buffer_clip_norm: float | None = ranged("(0, 1e9]", None)
    noise_multiplier: float | None = ranged("[0, 1e6]", None)
    target_epsilon: float | None = ranged("(0, 1e6]", None)
    on_target: Literal["derive_noise", "stop"] = "derive_noise"
    delta: float = ranged("(0, 0.5]", 1e-5)
    adaptive_clip: bool = False
    target_quantile: float = ranged("[0, 1]", 0.5)
    clip_lr: float = ranged("(0, 10]", 0.2)
    count_noise_std: float | None = ranged("(0, 1e6]", None)
    seeded_noise: bool = False

    def __post_init__(self) -> None:
        check_fields(self, "fl.privacy.dp")
        key = "fl.privacy.dp"
        if self.mode == "off":
            return
        if self.noise_multiplier is None and self.target_epsilon is None:
            raise ConfigError(f"{key}.noise_multiplier", f"required by mode '{self.mode}' (or give {key}.target_epsilon)")
        if self.target_epsilon is not None and self.on_target == "derive_noise" and self.noise_multiplier is not None:
            raise ConfigError(f"{key}.noise_multiplier", f"is derived from {key}.target_epsilon with on_target "
                              "'derive_noise'; leave it out, or use on_target 'stop' to stop at the budget")
        if self.target_epsilon is not None and self.on_target == "stop" and self.noise_multiplier is None:
            raise ConfigError(f"{key}.noise_multiplier", "required by on_target 'stop' (the run stops at the budget)")
        if self.adaptive_clip and self.mode != "central":
            raise ConfigError(f"{key}.adaptive_clip",
                              "adaptive clipping needs the server's noisy count: mode 'central' only")


@dataclass(frozen=True)
class SecAggConfig:
    """``fl.privacy.secagg``: secure aggregation (Bonawitz et al., CCS 2017), the server learns
    only the round's sum. Updates are fixed point mod 2^``bits``; each coordinate of a parameter's
    change is clamped to ``clip_value`` (to the DP clip norm when DP is on), each key gets the finest scale
    its bound allows; ``threshold``: share of a
    round's participants (at least 2) whose shares rebuild a secret; ``buffer_clip_value``: the bound for
    buffers (BatchNorm's running statistics move by far more than weights in a round); ``timeout_s``: wall-clock
    deadline of each extra protocol stage (None: none); ``neighbours``: a client masks with and shares its
    secrets among this many others (every other client in smaller rounds; SecAgg+'s sparse graph, Bell et
    al., CCS 2020, in larger ones, so its cost grows with this degree, not with the round)."""

    enabled: bool = False
    bits: int = ranged("[16, 62]", 32)
    threshold: float = ranged("(0.5, 1]", 0.6)
    clip_value: float = ranged("(0, 1e9]", 10.0)
    buffer_clip_value: float = ranged("(0, 1e9]", 1e4)
    timeout_s: float | None = ranged("(0, 1e7]", None)
    neighbours: int = ranged("[2, 100000]", 16)

    def __post_init__(self) -> None:
        check_fields(self, "fl.privacy.secagg")


@dataclass(frozen=True)
class PrivacyConfig:
    """``fl.privacy``: ``dp`` and ``secagg``, independent and combinable."""

    dp: DPConfig = field(default_factory=DPConfig)
    secagg: SecAggConfig = field(default_factory=SecAggConfig)

    def __post_init__(self) -> None:
        check_fields(self, "fl.privacy")

    @property
    def enabled(self) -> bool:
        return self.dp.mode != "off" or self.secagg.enabled
