"""Experiment configuration: frozen dataclasses loaded from YAML.

Defaults follow the paper (Sec. V-A: Adam 4e-4, beta_ch 0.75, beta_reg 0.25, 1 local
epoch) at a size that runs on a laptop; grid files in ``sweeps/`` override them.
Every unknown key or invalid value raises :class:`ConfigError` naming the dotted key.

Numbers follow one rule (:func:`fedrsu.common.configtools.check_number`): each int/float field declares
its interval with :func:`~fedrsu.common.configtools.ranged` next to its default, values must be finite
(no ``.nan``/``.inf``) and inside it, and a bool is not a number. ``python -m fedrsu.config``
prints the table of every numeric key and its range.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from fedrsu.common.configtools import ConfigError, check_fields, deep_merge, from_dict, ranged, set_dotted, to_dict
from fedrsu.common.yaml_files import load_yaml_file, load_yaml_text
from fedrsu.catalog import SEEN_RSU_CLIENTS, UNSEEN_RSU_CLIENTS, check_client_ids, client_info
from fedrsu.catalog import population as catalog_population
from fedrsu.config.stragglers import StragglerConfig
from fedrsu.config.privacy import PrivacyConfig
from fedrsu.config.compression import CompressionConfig, is_none
from fedrsu.config.async_fl import AsyncConfig

__all__ = [
    "ConfigError", "DataConfig", "PopulationConfig", "ModelConfig", "LossConfig", "TrainConfig", "FLConfig",
    "RuntimeConfig", "EvalConfig", "ExperimentConfig", "load_config", "config_from_dict",
    "parse_override", "apply_overrides", "MIN_CLIENT_CPUS", "SEED_RANGE",
]

MIN_CLIENT_CPUS = 0.05  # the smallest CPU share of a client actor (actors.resources plans no smaller one)
SEED_RANGE = "[0, 4294967295]"  # seeds: what numpy and torch take everywhere
COUNT = "[1, 1000000]"  # a count of steps, pairs or points
K_NEIGHBOURS = "[1, 1024]"  # a neighbourhood size
RADIUS_M = "(0, 1000]"  # a radius in metres
WEIGHT = "[0, 1000]"  # a loss weight


def _mix(key: str, mix: Mapping[str, float], need_gt: bool) -> None:
    check_client_ids(list(mix), key, population_ids=False)
    if not any(w > 0 for w in mix.values()):
        raise ConfigError(key, "needs at least one profile with a positive weight")
    if need_gt:
        lacking = sorted(c for c, w in mix.items() if w > 0 and not client_info(c).has_gt)
        if lacking:
            raise ConfigError(key, f"profiles {lacking} have no ground truth, so their RSUs cannot be evaluated; "
                                   "give them weight 0 or drop them")


@dataclass(frozen=True)
class PopulationConfig:
    """``data.population``: N virtual RSUs with stable ids, drawn from the 21 sensor profiles
    (:mod:`fedrsu.catalog.population`); synthetic data, generated per client on first use."""

    count: int = ranged(f"[1, {catalog_population.MAX_COUNT}]", 100)  # training RSUs pop/00000 ...
    unseen: int = ranged(f"[0, {catalog_population.MAX_UNSEEN}]", 3)  # held-out RSUs pop/u0000 ... (evaluation only)
    # profile (catalogue client id) -> weight; default: the RSU-SF seen clients, one each
    profiles: dict[str, float] = ranged(WEIGHT, default_factory=lambda: dict.fromkeys(SEEN_RSU_CLIENTS, 1.0))
    # the held-out RSUs' mix (profiles with ground truth); default: the Campus RSUs, as in the paper
    unseen_profiles: dict[str, float] = ranged(WEIGHT, default_factory=lambda: dict.fromkeys(UNSEEN_RSU_CLIENTS, 1.0))
    train_pairs: int = ranged("[1, 10000]", 2)  # per RSU
    test_pairs: int = ranged("[1, 10000]", 1)  # per RSU with ground truth
    eval_clients: int | None = ranged(f"[1, {catalog_population.MAX_COUNT}]", 20)  # seen RSUs evaluated (fixed, seeded); None: all
    seed: int = ranged(SEED_RANGE, 0)  # ids -> profiles and the evaluation subset (scenes follow data.seed)

    def __post_init__(self) -> None:
        check_fields(self, "data.population")
        _mix("data.population.profiles", self.profiles, need_gt=False)
        if self.unseen:
            _mix("data.population.unseen_profiles", self.unseen_profiles, need_gt=True)


@dataclass(frozen=True)
class DataConfig:
    """Which clients exist and where their shards come from.

    ``population`` replaces the catalogue clients by virtual RSUs; it then owns the clients, so
    ``clients``, ``unseen_clients`` and ``vehicle_clients`` must keep their defaults.
    """

    source: Literal["synthetic", "shards"] = "synthetic"
    shard_dir: str | None = None  # root of converted shards (source=shards)
    synthetic_size: str = "smoke"  # size preset of the synthetic RSU-SF generator
    clients: tuple[str, ...] = SEEN_RSU_CLIENTS  # training clients (seen)
    unseen_clients: tuple[str, ...] = UNSEEN_RSU_CLIENTS  # held out, evaluation only
    vehicle_clients: int = ranged("[0, 4]", 0)  # V: how many vehicle clients join training (paper Table 8)
    num_points: int = ranged(COUNT, 512)  # points sampled per cloud for training and evaluation
    cache_dir: str | None = None  # synthetic shard cache; default ~/.cache/fedrsu
    seed: int = ranged(SEED_RANGE, 0)  # data seed (scenes), independent of the experiment seed
    population: PopulationConfig | None = None  # virtual RSUs instead of the catalogue clients
    # share of each seen client's training pairs held out as its validation split (seeded by data seed and client;
    # never a test pair): scored every evaluation round as val/seen/*, what a grid's search: tunes on
    val_share: float = ranged("[0, 0.5]", 0.0)

    def __post_init__(self) -> None:
        check_fields(self, "data")
        if self.source == "shards" and not self.shard_dir:
            raise ConfigError("data.shard_dir", "required when data.source is 'shards'")
        if not self.clients:
            raise ConfigError("data.clients", "at least one training client is required")
        check_client_ids(self.clients, "data.clients", population_ids=False)
        check_client_ids(self.unseen_clients, "data.unseen_clients", population_ids=False)
        overlap = set(self.clients) & set(self.unseen_clients)
        if overlap:
            raise ConfigError("data.unseen_clients", f"clients {sorted(overlap)} are also training clients")
        if self.population is not None:
            self._check_population()

    def _check_population(self) -> None:
        if self.source != "synthetic":
            raise ConfigError("data.population", f"needs data.source 'synthetic' (it is '{self.source}'): a population's "
                                                 "RSUs are generated on first use")
        for key, default in (("clients", SEEN_RSU_CLIENTS), ("unseen_clients", UNSEEN_RSU_CLIENTS), ("vehicle_clients", 0)):
            if getattr(self, key) != default:
                raise ConfigError(f"data.{key}", "is set together with data.population, which defines the clients; "
                                                 f"drop data.{key} or data.population")


@dataclass(frozen=True)
class ModelConfig:
    backbone: str = "flownet3d"
    preset: str = "tiny"
    options: dict[str, Any] = field(default_factory=dict)  # builder keyword overrides

    def __post_init__(self) -> None:
        check_fields(self, "model")


@dataclass(frozen=True)
class LossConfig:
    """Self-supervised loss, paper Eq. (1)-(3); the variants are documented in :mod:`fedrsu.sceneflow.losses`.

    ``chamfer``/``smoothness`` "paper"/"knn" are the paper's equations; "reference" is the
    FedRSU code's ``unsup_l1_seq`` (FlowStep3D's loss: L2 Chamfer both ways, L1 kNN +
    ball-query smoothness with the ``ref_*`` settings); "pointpwc" is PointPWC-Net's.
    """

    chamfer: Literal["paper", "bidirectional", "reference", "pointpwc"] = "paper"
    smoothness: Literal["knn", "reference", "pointpwc"] = "knn"
    beta_ch: float = ranged(WEIGHT, 0.75)
    beta_reg: float = ranged(WEIGHT, 0.25)
    beta_lap: float = ranged(WEIGHT, 0.0)  # PointPWC-Net's Laplacian (curvature) term; 0.3 in PointPWC-Net
    smooth_k: int = ranged(K_NEIGHBOURS, 8)  # Eq. (2) neighbours
    smooth_radius: float | None = ranged(RADIUS_M, None)  # Eq. (2): neighbours farther than this count as the point itself
    static_weighting: Literal["static", "dynamic"] = "static"  # Chamfer weight s_a (paper) or 1 - s_a (reference code)
    ref_knn_k: int = ranged(K_NEIGHBOURS, 48)
    ref_knn_radius: float = ranged(RADIUS_M, 0.5)
    ref_knn_weight: float = ranged(WEIGHT, 3.0)
    ref_ball_k: int = ranged(K_NEIGHBOURS, 64)
    ref_ball_radius: float = ranged(RADIUS_M, 1.5)
    ref_ball_weight: float = ranged(WEIGHT, 1.0)
    lap_k: int = ranged(K_NEIGHBOURS, 10)
    lap_interp_k: int = ranged(K_NEIGHBOURS, 5)
    # per unrolled prediction; None: see losses.default_iteration_weights
    iteration_weights: tuple[float, ...] | None = ranged(WEIGHT, None)
    multimodal_clients: int = ranged("[0, 100]", 0)  # M: camera clients that weight Chamfer by static probability

    def __post_init__(self) -> None:
        check_fields(self, "loss")
        if self.iteration_weights is not None and not self.iteration_weights:
            raise ConfigError("loss.iteration_weights", "must be null or a non-empty list")


@dataclass(frozen=True)
class TrainConfig:
    """Client-side optimisation (paper Sec. V-A)."""

    optimizer: Literal["adam", "sgd"] = "adam"
    lr: float = ranged("(0, 10]", 4e-4)
    weight_decay: float = ranged("[0, 10]", 0.0)
    momentum: float = ranged("[0, 1)", 0.0)  # sgd only
    batch_size: int = ranged("[1, 65536]", 4)
    local_epochs: float = ranged("(0, 1000]", 1.0)
    max_local_steps: int | None = ranged(COUNT, None)  # cap on optimizer steps per round
    grad_clip: float | None = ranged("(0, 1e6]", None)  # max gradient norm
    # arithmetic of the forward pass: fp32, or bf16 / fp16 autocast (fp16 with a gradient
    # scaler); weights, optimizer state and the loss stay fp32 (fedrsu.common.precision)
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"

    def __post_init__(self) -> None:
        check_fields(self, "train")


@dataclass(frozen=True)
class FLConfig:
    algorithm: str = "fedavg"
    rounds: int = ranged("[1, 100000]", 3)
    participation: float = ranged("(0, 1]", 1.0)  # fraction of training clients sampled per round
    # algorithm hyperparameters: floats must be finite here; names and ranges are the algorithm's (build_algorithm)
    hparams: dict[str, Any] = field(default_factory=dict)
    eval_every: int = ranged("[1, 100000]", 1)
    stragglers: StragglerConfig = field(default_factory=StragglerConfig)  # simulated clock + policy
    # a client failing more than this share of the rounds it was asked to train (or every one) fails the trial
    max_client_failure_share: float = ranged("[0, 1]", 0.5)
    privacy: PrivacyConfig = field(default_factory=PrivacyConfig)  # client-level DP and secure aggregation
    # sync: rounds of sampled clients (the paper's); async: FedBuff / FedAsync on the simulated clock, a "round"
    # being one server step of fl.async.buffer_size updates (fedrsu.fl.asynchronous)
    mode: Literal["sync", "async"] = "sync"
    async_: AsyncConfig = field(default_factory=AsyncConfig, metadata={"key": "async"})
    # codec chains of the upload (and download), error feedback (fedrsu.fl.compression)
    compression: CompressionConfig = field(default_factory=CompressionConfig)

    def __post_init__(self) -> None:
        check_fields(self, "fl")
        if self.compression.enabled and self.privacy.secagg.enabled:
            raise ConfigError("fl.compression.upload", "secure aggregation sends each update as fixed-point integers "
                              "mod 2^fl.privacy.secagg.bits, masked so that only the sum is readable: that quantisation "
                              "is its compression (lower fl.privacy.secagg.bits to send fewer bytes), and a codec's "
                              "output cannot be masked and summed; set fl.compression to none or turn secagg off")
        if not is_none(self.compression.upload) and self.privacy.dp.mode == "central":
            raise ConfigError("fl.compression.upload", "central DP's noise is calibrated to the clip norm of what the "
                              "server sums, and a decoded update can exceed it (rounding up, stochastic rounding, the "
                              "error-feedback residual added to it); use fl.privacy.dp.mode 'local', whose clipped "
                              "and noised update compression only post-processes, or no upload compression")
        if self.compression.enabled and self.mode == "async":
            raise ConfigError("fl.compression.upload", "fl.mode 'async' times and counts its uploads as float32 "
                              "weights; compressed updates are supported in fl.mode 'sync' only")
        if self.mode != "async":
            return
        if self.privacy.enabled:
            raise ConfigError("fl.mode", "'async' applies updates one buffer at a time as they arrive, and fl.privacy "
                              "(DP's accounting over sampled rounds, secure aggregation over a round's cohort) needs "
                              "rounds: turn fl.privacy off or use fl.mode 'sync'")
        if self.participation < 1.0:
            raise ConfigError("fl.participation", f"is {self.participation:g}, but fl.mode 'async' starts clients as "
                              "slots free up (fl.async.concurrency at once), not a sampled share per round: leave it at 1")
        if self.stragglers.policy == "overselect":
            raise ConfigError("fl.stragglers.policy", "'overselect' keeps the first K of a round's cohort; fl.mode "
                              "'async' has no cohort (its buffer keeps the first fl.async.buffer_size arrivals)")


@dataclass(frozen=True)
class FaultInjection:
    """``runtime.inject``: real faults for drills and tests of the Ray runtime (off by default).

    Keys are client ids (``central`` for Central's pooled client).
    """

    delay_s: dict[str, float] = ranged("[0, 3600]", default_factory=dict)  # extra wall-clock seconds per mini-batch
    crash: dict[str, tuple[int, ...]] = ranged("[0, 100000]", default_factory=dict)  # rounds in which the client's actor dies

    def __post_init__(self) -> None:
        check_fields(self, "runtime.inject")
        for name in ("delay_s", "crash"):
            ids = [c for c in getattr(self, name) if c != "central"]
            check_client_ids(ids, f"runtime.inject.{name}")


@dataclass(frozen=True)
class RuntimeConfig:
    """Resources and fault handling of one trial; ``None`` means derived from the cluster.

    ``round_timeout_s`` is a real wall-clock deadline on a round's client work (late work is
    cancelled and dropped), separate from the simulated clock of ``fl.stragglers``.
    """

    client_cpus: float | None = ranged(f"[{MIN_CLIENT_CPUS}, 1024]", None)
    server_cpus: float = ranged("[0, 1024]", 0.05)
    # where models train: "auto" takes the GPU Ray gave the actor (CUDA), else the CPU;
    # "cuda" requires one (an error before anything starts otherwise); "cpu" never uses one
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # GPU share of each client actor (0.25: four clients share one GPU); None: derived from the
    # cluster's GPUs (none on a CPU cluster or with device "cpu"); 0: no GPU
    client_gpus: float | None = ranged("[0, 64]", None)
    # GPUs of the server actor (it aggregates on the host; Central's pooled client is a client actor)
    server_gpus: float = ranged("[0, 64]", 0.0)
    # memory reserved per client actor; None: estimated from the model and points
    client_memory_gb: float | None = ranged("(0, 4096]", None)
    torch_threads: int | None = ranged("[1, 1024]", None)
    placement: Literal["pack", "spread"] = "pack"  # placement-group strategy of a trial's actors
    round_timeout_s: float | None = ranged("(0, 1e7]", None)  # wall-clock seconds (1e7: about 4 months)
    max_restarts: int = ranged("[0, 1000]", 3)  # restarts of a dead client actor (it is restored from the last checkpoint)
    checkpoint_every: int = ranged("[1, 100000]", 1)  # rounds between a trial's round checkpoints
    max_concurrent_fits: int | None = ranged("[1, 10000]", None)  # clients training at once (None: as many as their reserved CPUs)
    # clients hosted by one client actor: 1 (one actor per RSU, the paper's system model), N, or
    # "auto" (as many actors as the trial's CPU or GPU slots); hosted clients keep their shard,
    # model and personal state in that actor across rounds (actors.hosting)
    clients_per_actor: int | Literal["auto"] = ranged("[1, 1000000]", 1)
    # built clients an actor keeps at most; more hosted clients are parked as their state (a
    # population's memory stays what its recently sampled clients use) and rebuilt when sampled again
    live_clients_per_actor: int = ranged("[1, 1000000]", 64)
    inject: FaultInjection = field(default_factory=FaultInjection)

    def __post_init__(self) -> None:
        check_fields(self, "runtime")
        if self.device == "cpu" and self.client_gpus:
            raise ConfigError("runtime.client_gpus", f"is {self.client_gpus:g} but runtime.device is 'cpu'; "
                              "set runtime.device to auto or cuda, or client_gpus to 0")
        if self.client_gpus is not None and self.client_gpus > 1 and self.client_gpus != int(self.client_gpus):
            raise ConfigError("runtime.client_gpus", f"a share above 1 GPU must be a whole number, got {self.client_gpus:g}")


@dataclass(frozen=True)
class EvalConfig:
    max_pairs: int | None = ranged(COUNT, None)  # cap test pairs per client
    batch_size: int = ranged("[1, 65536]", 4)
    # share of each test cloud drawn from points inside tracked boxes: 0 samples uniformly;
    # 0.8 is the FedRSU reference's test sampler (scene_flow.py: 80 % tracked, 20 % other);
    # pairs without tracked masks are sampled uniformly
    tracked_share: float = ranged("[0, 1)", 0.0)

    def __post_init__(self) -> None:
        check_fields(self, "eval")


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "fedrsu"
    seed: int = ranged(SEED_RANGE, 0)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    fl: FLConfig = field(default_factory=FLConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        check_fields(self, "")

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
    try:
        return key, load_yaml_text(raw, "value")
    except ConfigError as exc:
        raise ConfigError(key, f"the value of --set {text!r} is not valid YAML ({str(exc)[:200]}); "
                               "quote a string, e.g. --set 'name=\"a: b\"'") from exc


def apply_overrides(data: Mapping[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    out = deep_merge(data, {})
    for text in overrides:
        key, value = parse_override(text)
        set_dotted(out, key, value)
    return out


def load_yaml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The mapping in YAML file ``path`` (``{}`` when empty), read by the strict, bounded loader
    (:mod:`fedrsu.common.yaml_files`: no repeated keys, no aliases, a regular file of at most 1 MiB)."""
    data = load_yaml_file(path, what)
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

