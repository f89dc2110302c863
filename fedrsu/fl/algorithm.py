"""An FL algorithm is a value built from small hooks over one round loop and one local loop.

``Algorithm`` declares only what differs from FedAvg (McMahan et al., AISTATS 2017):
client phases with their hooks, how weights are distributed, how updates are aggregated,
the server optimizer (the averaged update is a pseudo-gradient; SGD(lr=1) is FedAvg),
server hooks, and an optional fine-tuning phase run before personalised evaluation.
Algorithms register a builder under a name with documented hyperparameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.fl.wire import ClientUpdate, Distribution


# --------------------------------------------------------------------------- client side
@dataclass
class ClientContext:
    """What a client hook sees: the round's starting weights and this client's state.

    ``state`` persists across rounds and goes into checkpoints (SCAFFOLD's c_i, FedDyn's
    g_i, FedPer's head, Ditto's personal model); ``scratch`` lives for one ``fit`` only.
    A hook may set ``upload`` to send other weights than the trained global model (pFedMe).
    """

    client_id: str
    round: int
    model: torch.nn.Module  # the module trained in the current phase
    global_params: P.Params  # the round's starting weights as received
    broadcast: Mapping[str, P.Params]  # server-side extras (e.g. SCAFFOLD's c)
    state: dict[str, Any]  # this client's persistent algorithm state (checkpointed)
    lr: float = 0.0
    optimizer: str = "adam"  # the local optimizer's name (train.optimizer)
    momentum: float = 0.0  # its momentum (SGD only)
    steps: int = 0  # optimizer steps taken so far this round (all phases)
    num_samples: int = 0
    extras: dict[str, P.Params] = field(default_factory=dict)  # uploaded next to the weights
    exclude_keys: set[str] = field(default_factory=set)  # weights that never leave the client
    upload: P.Params | None = None  # replaces the trained global model as the upload
    scratch: dict[str, Any] = field(default_factory=dict)  # per-fit values shared by hooks

    def anchor(self, name: str = "global") -> dict[str, torch.Tensor]:
        """The round's received weights as tensors keyed like ``named_parameters``, cached."""
        key = f"anchor:{name}"
        if key not in self.scratch:
            src = self.global_params if name == "global" else self.scratch[name]
            self.scratch[key] = self.tensors(src)
        return self.scratch[key]

    def tensors(self, arrays: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Host arrays (or scalars) as float32 tensors on the device of the trained model, keyed
        like its parameters (those present in ``arrays``): what hooks combine with parameters."""
        return {k: torch.as_tensor(np.asarray(arrays[k], dtype=np.float32), device=p.device)
                for k, p in trainable_params(self.model) if k in arrays}


def trainable_params(model: torch.nn.Module) -> Iterator[tuple[str, torch.nn.Parameter]]:
    """Parameters (never BatchNorm buffers: those are averaged, not optimised)."""
    return iter(model.named_parameters())


def head_keys(model: torch.nn.Module) -> list[str]:
    """State-dict keys of the backbone's declared head (``head_prefixes``), buffers included."""
    prefixes = tuple(getattr(model, "head_prefixes", ()))
    if not prefixes:
        raise ValueError(f"{type(model).__name__} declares no head_prefixes; it cannot keep a personal head")
    return [k for k in model.state_dict() if k.startswith(prefixes)]


def sq_distance(model: torch.nn.Module, anchor: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """||theta - anchor||^2 over the trainable parameters present in ``anchor``."""
    terms = [((p - anchor[k]) ** 2).sum() for k, p in trainable_params(model) if k in anchor]
    return torch.stack(terms).sum() if terms else torch.zeros((), device=model_device(model))


def model_device(model: torch.nn.Module) -> torch.device:
    """The device of ``model``'s parameters (the CPU for a model without any)."""
    return next((p.device for p in model.parameters()), torch.device("cpu"))


class ClientHook:
    """Client hook points; override what you need. Hooks are immutable values."""

    name = "hook"

    def on_round_start(self, ctx: ClientContext) -> None: ...

    def extra_loss(self, ctx: ClientContext, model: torch.nn.Module) -> torch.Tensor | None:
        return None

    def on_before_optimizer_step(self, ctx: ClientContext, model: torch.nn.Module) -> None: ...

    def on_after_optimizer_step(self, ctx: ClientContext, model: torch.nn.Module) -> None: ...

    def on_batch_end(self, ctx: ClientContext, model: torch.nn.Module) -> None:
        """After a mini-batch's ``ClientPhase.inner_steps`` optimizer steps (pFedMe's outer step)."""

    def on_round_end(self, ctx: ClientContext) -> None: ...

    def personalize(self, ctx: ClientContext) -> None:
        """Adjust ``ctx.model`` into this client's personalised model before evaluation."""


@dataclass(frozen=True)
class ClientPhase:
    """One pass of the local loop: which model, how long, which parameters train.

    ``inner_steps`` optimizer steps are taken on each mini-batch (pFedMe's inner solve);
    the step budget of stragglers counts mini-batches.
    """

    model: str = "global"  # "global": the round's weights; "personal": the persistent personal model
    epochs: float | None = None  # None: train.local_epochs
    trainable: str = "all"  # "all" | "head" | "body" (the backbone's declared head)
    hooks: tuple[ClientHook, ...] = ()
    inner_steps: int = 1

    def __post_init__(self) -> None:
        if self.model not in ("global", "personal"):
            raise ValueError(f"ClientPhase.model must be 'global' or 'personal', got {self.model!r}")
        if self.trainable not in ("all", "head", "body"):
            raise ValueError(f"ClientPhase.trainable must be all/head/body, got {self.trainable!r}")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError(f"ClientPhase.epochs must be > 0, got {self.epochs}")
        if self.inner_steps < 1:
            raise ValueError(f"ClientPhase.inner_steps must be >= 1, got {self.inner_steps}")


# --------------------------------------------------------------------------- server side
@dataclass
class ServerContext:
    round: int
    old_params: P.Params
    new_params: P.Params  # hooks may replace entries
    updates: list[ClientUpdate]
    state: dict[str, Any]  # server hook state (checkpointed)
    broadcast: dict[str, P.Params]  # extras sent with the next round's weights
    population: int  # number of training clients
    trainable: frozenset[str] = frozenset()  # keys the server optimises (buffers are averaged)
    sent: Mapping[str, P.Params] = field(default_factory=dict)  # weights each client started from


class ServerHook:
    name = "server_hook"

    def after_aggregate(self, ctx: ServerContext) -> None: ...


@dataclass(frozen=True)
class ServerOptSpec:
    """Server optimizer on the pseudo-gradient ``w - avg`` (Reddi et al., ICLR 2021).

    sgd(lr=1) reproduces FedAvg; sgd(momentum) is FedAvgM; adam is torch Adam;
    adagrad/yogi follow Reddi et al. Algorithm 2 (first moment beta1, v initialised to tau^2).
    """

    name: str = "sgd"  # sgd | adam | adagrad | yogi
    lr: float = 1.0
    momentum: float = 0.0
    betas: tuple[float, float] = (0.9, 0.99)
    tau: float = 1e-3  # adaptivity (eps) of FedAdam / FedAdagrad / FedYogi

    def __post_init__(self) -> None:
        if self.name not in ("sgd", "adam", "adagrad", "yogi"):
            raise ValueError(f"unknown server optimizer '{self.name}' (sgd, adam, adagrad, yogi)")
        if self.lr <= 0:
            raise ValueError(f"server_lr must be > 0, got {self.lr}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        if not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas must be in [0, 1), got {self.betas}")
        if self.tau <= 0:
            raise ValueError(f"tau must be > 0, got {self.tau}")

    @property
    def is_plain_average(self) -> bool:
        return self.name == "sgd" and self.lr == 1.0 and self.momentum == 0.0


Aggregator = Callable[[list[ClientUpdate], P.Params, frozenset[str]], P.Params]  # (updates, old, trainable keys)
Distributor = Callable[[P.Params, list[str], dict[str, Any], Mapping[str, P.Params]], Distribution]


def _with_params(updates: list[ClientUpdate]) -> list[ClientUpdate]:
    return [u for u in updates if u.params is not None]


def sample_weighted_mean(updates: list[ClientUpdate], global_params: P.Params, trainable: frozenset[str] = frozenset()) -> P.Params:
    """FedAvg aggregation (paper Eq. (6)): mean of uploaded weights weighted by sample count."""
    ups = _with_params(updates)
    return P.weighted_average([u.params for u in ups], [float(u.num_samples) for u in ups])


def uniform_mean(updates: list[ClientUpdate], global_params: P.Params, trainable: frozenset[str] = frozenset()) -> P.Params:
    """Unweighted mean over the participants (FedDyn's and SCAFFOLD's server average)."""
    ups = _with_params(updates)
    return P.weighted_average([u.params for u in ups], [1.0] * len(ups))


def broadcast(global_params: P.Params, client_ids: list[str], server_state: dict[str, Any], extras: Mapping[str, P.Params]) -> Distribution:
    return Distribution(shared=global_params, extras=dict(extras))


SEEDED_KEY = "seeded"  # ServerState.hook_state: the clients that hold their own model (checkpointed)


def send_until_seeded(global_params: P.Params, client_ids: list[str], server_state: dict[str, Any],
                      extras: Mapping[str, P.Params]) -> Distribution:
    """The weights go to a client only until it has arrived once with a model of its own (its starting point):
    for algorithms that never train the global model (Local, paper Sec. V-B, communicates nothing)."""
    seeded = set(server_state.get(SEEDED_KEY, ()))
    return Distribution(shared=None, per_client={c: global_params for c in client_ids if c not in seeded},
                        extras=dict(extras))


class RecordSeeded(ServerHook):
    """Marks the clients that arrived as holding their own model (:func:`send_until_seeded`)."""

    name = "record_seeded"

    def after_aggregate(self, ctx: ServerContext) -> None:
        arrived = {u.client_id for u in ctx.updates}
        ctx.state[SEEDED_KEY] = sorted(set(ctx.state.get(SEEDED_KEY, ())) | arrived)


@dataclass(frozen=True)
class Algorithm:
    name: str
    phases: tuple[ClientPhase, ...] = (ClientPhase(),)
    upload: str = "global"  # "global": send the trained global-phase weights; "none": nothing (Local)
    distribute: Distributor = broadcast
    aggregate: Aggregator = sample_weighted_mean
    server_opt: ServerOptSpec = ServerOptSpec()
    server_hooks: tuple[ServerHook, ...] = ()
    pooled_data: bool = False  # Central: one client holding every training client's data
    eval_model: str = "global"  # model behind per-client (pFL) metrics: "global" | "personal"
    finetune: ClientPhase | None = None  # run on a copy of the global model before pFL evaluation
    hparams: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.upload not in ("global", "none"):
            raise ValueError(f"Algorithm.upload must be 'global' or 'none', got {self.upload!r}")
        if self.eval_model not in ("global", "personal"):
            raise ValueError(f"Algorithm.eval_model must be 'global' or 'personal', got {self.eval_model!r}")

    @property
    def client_hooks(self) -> tuple[ClientHook, ...]:
        return tuple(h for ph in self.phases for h in ph.hooks)

    @property
    def averages_uploads(self) -> bool:
        """True when the server's aggregate is the sample-weighted mean of the uploaded weights of clients that
        all received the same weights and upload nothing else the server needs: what ``fl.privacy`` (DP-FedAvg's
        clipped mean, secure aggregation's sum) can replace. FedAvg, FedAvgM, FedProx, FedAdam/FedAdagrad/FedYogi
        (and the +FT, Ditto, FedPer, FedRep, pFedMe variants) qualify; Local, Central, SCAFFOLD, FedDyn, FedNova
        and pFedGraph do not."""
        return (self.upload == "global" and not self.pooled_data and self.aggregate is sample_weighted_mean
                and self.distribute is broadcast and not self.server_hooks)

    @property
    def personalizes(self) -> bool:
        """True when per-client metrics need a model other than the global one."""
        return (self.eval_model != "global" or self.finetune is not None
                or any(type(h).personalize is not ClientHook.personalize for h in self.client_hooks))


# --------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class HParam:
    name: str
    default: Any
    doc: str
    range: str | None = None  # allowed interval, e.g. "(0, 10]" (fedrsu.common.configtools.Range); checked by build_algorithm


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    builder: Callable[..., Algorithm]
    hparams: tuple[HParam, ...]
    paper: str
    kind: str  # "gfl" | "pfl" | "baseline"
    display: str = ""  # the paper's name for it ("FedAvg", "FedProx+FT", "Central Learning")
    order: int = 0  # its place in the paper's tables (ascending)
    summary: str = ""  # what differs from FedAvg, in a few words (docs/ALGORITHMS.md)


_REGISTRY: dict[str, AlgorithmEntry] = {}
KINDS = ("baseline", "gfl", "pfl")


def register_algorithm(name: str, *, paper: str, kind: str, display: str, order: int, summary: str = "",
                       hparams: tuple[HParam, ...] = ()) -> Callable:
    """Register ``builder(**hparams) -> Algorithm`` under ``name``; ``display`` and ``order`` are the
    name and place the report's tables give it, ``summary`` the docs table's one-liner."""
    if kind not in KINDS:
        raise ValueError(f"algorithm '{name}': kind must be one of {KINDS}, got {kind!r}")

    def deco(builder: Callable[..., Algorithm]) -> Callable[..., Algorithm]:
        if name in _REGISTRY:
            raise ValueError(f"algorithm '{name}' is registered twice")
        _REGISTRY[name] = AlgorithmEntry(name, builder, hparams, paper, kind, display, order, summary)
        return builder

    return deco


def registered() -> Mapping[str, AlgorithmEntry]:
    """The entries registered so far (``fedrsu.fl.algorithms`` registers every algorithm on import)."""
    return dict(_REGISTRY)
