"""Experiment configuration: frozen dataclasses loaded from YAML.

Defaults follow the paper (Sec. V-A: Adam 4e-4, beta_ch 0.75, beta_reg 0.25, 1 local
epoch) at a size that runs on a laptop; grid files in ``sweeps/`` override them.
Every unknown key or invalid value raises :class:`ConfigError` naming the dotted key.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, get_args, get_type_hints

import yaml

from fedrsu.configtools import ConfigError, deep_merge, from_dict, set_dotted, to_dict
from fedrsu.catalog import SEEN_RSU_CLIENTS, UNSEEN_RSU_CLIENTS, check_client_ids
from fedrsu.stragglers import StragglerConfig

__all__ = [
    "ConfigError", "DataConfig", "ModelConfig", "LossConfig", "TrainConfig", "FLConfig",
    "RuntimeConfig", "EvalConfig", "ExperimentConfig", "load_config", "config_from_dict",
    "parse_override", "apply_overrides",
]


def _positive(key: str, value: float | int | None, allow_zero: bool = False) -> None:
    if value is None:
        return
    if value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(key, f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


@dataclass(frozen=True)
class DataConfig:
    """Which clients exist and where their shards come from."""

    source: Literal["synthetic", "shards"] = "synthetic"
    shard_dir: str | None = None  # root of converted shards (source=shards)
    synthetic_size: str = "smoke"  # size preset of the synthetic RSU-SF generator
    clients: tuple[str, ...] = SEEN_RSU_CLIENTS  # training clients (seen)
    unseen_clients: tuple[str, ...] = UNSEEN_RSU_CLIENTS  # held out, evaluation only
    vehicle_clients: int = 0  # V: how many vehicle clients join training (paper Table 8)
    num_points: int = 512  # points sampled per cloud for training and evaluation
    cache_dir: str | None = None  # synthetic shard cache; default ~/.cache/fedrsu
    seed: int = 0  # data seed (scenes), independent of the experiment seed

    def __post_init__(self) -> None:
        if self.source == "shards" and not self.shard_dir:
            raise ConfigError("data.shard_dir", "required when data.source is 'shards'")
        if not self.clients:
            raise ConfigError("data.clients", "at least one training client is required")
        check_client_ids(self.clients, "data.clients")
        check_client_ids(self.unseen_clients, "data.unseen_clients")
        overlap = set(self.clients) & set(self.unseen_clients)
        if overlap:
            raise ConfigError("data.unseen_clients", f"clients {sorted(overlap)} are also training clients")
        if not 0 <= self.vehicle_clients <= 4:
            raise ConfigError("data.vehicle_clients", f"must be in 0..4, got {self.vehicle_clients}")
        _positive("data.num_points", self.num_points)


@dataclass(frozen=True)
class ModelConfig:
    backbone: str = "flownet3d"
    preset: str = "tiny"
    options: dict[str, Any] = field(default_factory=dict)  # builder keyword overrides


@dataclass(frozen=True)
class LossConfig:
    """Self-supervised loss, paper Eq. (1)-(3); the variants are documented in :mod:`fedrsu.losses`.

    ``chamfer``/``smoothness`` "paper"/"knn" are the paper's equations; "reference" is the
    FedRSU code's ``unsup_l1_seq`` (FlowStep3D's loss: L2 Chamfer both ways, L1 kNN +
    ball-query smoothness with the ``ref_*`` settings); "pointpwc" is PointPWC-Net's.
    """

    chamfer: Literal["paper", "bidirectional", "reference", "pointpwc"] = "paper"
    smoothness: Literal["knn", "reference", "pointpwc"] = "knn"
    beta_ch: float = 0.75
    beta_reg: float = 0.25
    beta_lap: float = 0.0  # PointPWC-Net's Laplacian (curvature) term; 0.3 in PointPWC-Net
    smooth_k: int = 8  # Eq. (2) neighbours
    smooth_radius: float | None = None  # Eq. (2): neighbours farther than this count as the point itself
    static_weighting: Literal["static", "dynamic"] = "static"  # Chamfer weight s_a (paper) or 1 - s_a (reference code)
    ref_knn_k: int = 48
    ref_knn_radius: float = 0.5
    ref_knn_weight: float = 3.0
    ref_ball_k: int = 64
    ref_ball_radius: float = 1.5
    ref_ball_weight: float = 1.0
    lap_k: int = 10
    lap_interp_k: int = 5
    iteration_weights: tuple[float, ...] | None = None  # per unrolled prediction; None: see losses.default_iteration_weights
    multimodal_clients: int = 0  # M: camera clients that weight Chamfer by static probability

    def __post_init__(self) -> None:
        for name in ("chamfer", "smoothness", "static_weighting"):
            allowed = get_args(get_type_hints(LossConfig)[name])
            if getattr(self, name) not in allowed:
                raise ConfigError(f"loss.{name}", f"must be one of {list(allowed)}, got {getattr(self, name)!r}")
        for name in ("beta_ch", "beta_reg", "beta_lap", "ref_knn_weight", "ref_ball_weight", "multimodal_clients"):
            _positive(f"loss.{name}", getattr(self, name), allow_zero=True)
        for name in ("smooth_k", "smooth_radius", "ref_knn_k", "ref_knn_radius", "ref_ball_k", "ref_ball_radius",
                     "lap_k", "lap_interp_k"):
            _positive(f"loss.{name}", getattr(self, name))
        if self.iteration_weights is not None:
            if not self.iteration_weights:
                raise ConfigError("loss.iteration_weights", "must be null or a non-empty list")
            for i, w in enumerate(self.iteration_weights):
                _positive(f"loss.iteration_weights[{i}]", w, allow_zero=True)


@dataclass(frozen=True)
class TrainConfig:
    """Client-side optimisation (paper Sec. V-A)."""

    optimizer: Literal["adam", "sgd"] = "adam"
    lr: float = 4e-4
    weight_decay: float = 0.0
    momentum: float = 0.0  # sgd only
    batch_size: int = 4
    local_epochs: float = 1.0
    max_local_steps: int | None = None  # cap on optimizer steps per round
    grad_clip: float | None = None
    # arithmetic of the forward pass: fp32, or bf16 / fp16 autocast (fp16 with a gradient
    # scaler); weights, optimizer state and the loss stay fp32 (fedrsu.precision)
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"

    def __post_init__(self) -> None:
        _positive("train.lr", self.lr)
        _positive("train.weight_decay", self.weight_decay, allow_zero=True)
        _positive("train.batch_size", self.batch_size)
        _positive("train.local_epochs", self.local_epochs)
        _positive("train.max_local_steps", self.max_local_steps)
        _positive("train.grad_clip", self.grad_clip)


@dataclass(frozen=True)
class FLConfig:
    algorithm: str = "fedavg"
    rounds: int = 3
    participation: float = 1.0  # fraction of training clients sampled per round
    hparams: dict[str, Any] = field(default_factory=dict)  # algorithm hyperparameters
    eval_every: int = 1
    stragglers: StragglerConfig = field(default_factory=StragglerConfig)  # simulated clock + policy

    def __post_init__(self) -> None:
        _positive("fl.rounds", self.rounds)
        _positive("fl.eval_every", self.eval_every)
        if not 0 < self.participation <= 1:
            raise ConfigError("fl.participation", f"must be in (0, 1], got {self.participation}")


@dataclass(frozen=True)
class FaultInjection:
    """``runtime.inject``: real faults for drills and tests of the Ray runtime (off by default).

    Keys are client ids (``central`` for Central's pooled client).
    """

    delay_s: dict[str, float] = field(default_factory=dict)  # extra wall-clock seconds per mini-batch
    crash: dict[str, tuple[int, ...]] = field(default_factory=dict)  # rounds in which the client's actor process dies

    def __post_init__(self) -> None:
        for name in ("delay_s", "crash"):
            ids = [c for c in getattr(self, name) if c != "central"]
            check_client_ids(ids, f"runtime.inject.{name}")
        for cid, s in self.delay_s.items():
            _positive(f"runtime.inject.delay_s.{cid}", s, allow_zero=True)
        for cid, rounds in self.crash.items():
            for i, r in enumerate(rounds):
                _positive(f"runtime.inject.crash.{cid}[{i}]", r, allow_zero=True)


@dataclass(frozen=True)
class RuntimeConfig:
    """Resources and fault handling of one trial; ``None`` means derived from the cluster.

    ``round_timeout_s`` is a real wall-clock deadline on a round's client work (late work is
    cancelled and dropped), separate from the simulated clock of ``fl.stragglers``.
    """

    client_cpus: float | None = None
    server_cpus: float = 0.05
    # where models train: "auto" takes the GPU Ray gave the actor (CUDA), else the CPU;
    # "cuda" requires one (an error before anything starts otherwise); "cpu" never uses one
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # GPU share of each client actor (0.25: four clients share one GPU); None: derived from the
    # cluster's GPUs (none on a CPU cluster or with device "cpu"); 0: no GPU
    client_gpus: float | None = None
    server_gpus: float = 0.0  # GPUs of the server actor (it aggregates on the host; Central's pooled client is a client actor)
    client_memory_gb: float | None = None  # memory reserved per client actor; None: estimated from the model and points
    torch_threads: int | None = None
    placement: Literal["pack", "spread"] = "pack"  # placement-group strategy of a trial's actors
    round_timeout_s: float | None = None
    max_restarts: int = 3  # restarts of a dead client actor (it is restored from the last checkpoint)
    checkpoint_every: int = 1  # rounds between a trial's round checkpoints
    max_concurrent_fits: int | None = None  # clients training at once (None: as many as their reserved CPUs)
    inject: FaultInjection = field(default_factory=FaultInjection)

    def __post_init__(self) -> None:
        _positive("runtime.client_cpus", self.client_cpus)
        _positive("runtime.server_cpus", self.server_cpus, allow_zero=True)
        _positive("runtime.client_gpus", self.client_gpus, allow_zero=True)
        _positive("runtime.server_gpus", self.server_gpus, allow_zero=True)
        _positive("runtime.client_memory_gb", self.client_memory_gb)
        if self.device == "cpu" and self.client_gpus:
            raise ConfigError("runtime.client_gpus", f"is {self.client_gpus:g} but runtime.device is 'cpu'; "
                              "set runtime.device to auto or cuda, or client_gpus to 0")
        if self.client_gpus is not None and self.client_gpus > 1 and self.client_gpus != int(self.client_gpus):
            raise ConfigError("runtime.client_gpus", f"a share above 1 GPU must be a whole number, got {self.client_gpus:g}")
        _positive("runtime.torch_threads", self.torch_threads)
        _positive("runtime.round_timeout_s", self.round_timeout_s)
        _positive("runtime.max_restarts", self.max_restarts, allow_zero=True)
        _positive("runtime.checkpoint_every", self.checkpoint_every)
        _positive("runtime.max_concurrent_fits", self.max_concurrent_fits)


@dataclass(frozen=True)
class EvalConfig:
    max_pairs: int | None = None  # cap test pairs per client
    batch_size: int = 4
    # share of each test cloud drawn from points inside tracked boxes: 0 samples uniformly;
    # 0.8 is the FedRSU reference's test sampler (scene_flow.py: 80 % tracked, 20 % other);
    # pairs without tracked masks are sampled uniformly
    tracked_share: float = 0.0

    def __post_init__(self) -> None:
        _positive("eval.max_pairs", self.max_pairs)
        _positive("eval.batch_size", self.batch_size)
        if not 0.0 <= self.tracked_share < 1.0:
            raise ConfigError("eval.tracked_share", f"must be in [0, 1), got {self.tracked_share!r}")


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "fedrsu"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    fl: FLConfig = field(default_factory=FLConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def with_overrides(self, overrides: Mapping[str, Any]) -> "ExperimentConfig":
        """Return a copy with dotted-key overrides applied (and validated)."""
        data = self.to_dict()
        for k, v in overrides.items():
            set_dotted(data, k, v)
        return config_from_dict(data)


def config_from_dict(data: Mapping[str, Any] | None) -> ExperimentConfig:
    return from_dict(ExperimentConfig, data or {})


def parse_override(text: str) -> tuple[str, Any]:
    """``"fl.rounds=5"`` -> ``("fl.rounds", 5)``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(text, "override must look like key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(text, "override has an empty key")
    return key, yaml.safe_load(raw)


def apply_overrides(data: Mapping[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    out = deep_merge(data, {})
    for text in overrides:
        key, value = parse_override(text)
        set_dotted(out, key, value)
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config file {path}: {exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{path}: invalid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: top level must be a mapping")
    return data


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """Load an experiment config from YAML, apply ``key=value`` overrides, validate."""
    data = apply_overrides(load_yaml(path), overrides)
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        err = ConfigError("", f"{exc} (in {path})")
        err.key = exc.key
        raise err from exc
