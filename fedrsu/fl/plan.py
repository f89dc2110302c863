"""Which clients a run has and what each holds, derived from the config and the algorithm.

Training clients train and (when their dataset has ground truth) are evaluated as *seen*
clients; held-out clients only evaluate (*unseen*, the Campus RSUs in the paper). Central
learning pools every training client's data into one client and keeps the seen clients as
evaluation-only clients, so the same evaluation protocol applies to every algorithm.

A population (``data.population``) replaces the catalogue: its ``count`` virtual RSUs train, its
``unseen`` ones only evaluate, and only a fixed, seeded subset of the seen ones
(``eval_clients``) is evaluated, so an evaluation round costs the same at 10,000 clients as at 200.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from fedrsu.fl.algorithm import Algorithm
from fedrsu.config import ExperimentConfig
from fedrsu.catalog import VEHICLE_CLIENTS, client_info
from fedrsu.catalog import population as P

CENTRAL_ID = "central"


@dataclass(frozen=True)
class ClientSpec:
    client_id: str
    train_sources: tuple[str, ...]  # clients whose training split this client holds
    eval_source: str | None  # client whose test split this client holds
    multimodal_sources: tuple[str, ...] = ()  # sources whose static probability weights Chamfer
    val_source: str | None = None  # seen client whose validation split (data.val_share) this client holds

    @property
    def trains(self) -> bool:
        return bool(self.train_sources)


@dataclass(frozen=True)
class ClientPlan:
    specs: tuple[ClientSpec, ...]
    population: tuple[str, ...]  # training clients, in sampling order
    seen: tuple[str, ...]  # clients evaluated as seen (their eval_source trained)
    unseen: tuple[str, ...]
    # whose own models Local's unseen metrics average (None: every training client; a population: its seen subset)
    unseen_models: tuple[str, ...] | None = None

    @cached_property
    def _by_id(self) -> dict[str, ClientSpec]:
        return {s.client_id: s for s in self.specs}

    def spec(self, client_id: str) -> ClientSpec:
        return self._by_id[client_id]


def training_clients(cfg: ExperimentConfig) -> tuple[str, ...]:
    if cfg.data.population is not None:
        return P.seen_ids(cfg.data.population)
    return tuple(cfg.data.clients) + VEHICLE_CLIENTS[: cfg.data.vehicle_clients]


def unseen_clients(cfg: ExperimentConfig) -> tuple[str, ...]:
    pop = cfg.data.population
    return P.unseen_ids(pop) if pop is not None else tuple(cfg.data.unseen_clients)


def multimodal_clients(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The first M training clients that have cameras use the multi-modal loss."""
    cams = []
    for c in training_clients(cfg):
        if len(cams) == cfg.loss.multimodal_clients:
            break
        if client_info(c, cfg.data.population).camera:
            cams.append(c)
    return tuple(cams)


def plan_clients(cfg: ExperimentConfig, algorithm: Algorithm) -> ClientPlan:
    train = training_clients(cfg)
    mm = set(multimodal_clients(cfg))
    pop = cfg.data.population
    with_gt = [c for c in train if client_info(c, pop).has_gt]
    if pop is not None:
        with_gt = list(P.eval_subset(pop, with_gt))
    unseen = tuple(c for c in unseen_clients(cfg) if client_info(c, pop).has_gt)
    specs: list[ClientSpec] = []
    val = cfg.data.val_share > 0
    if algorithm.pooled_data:
        specs.append(ClientSpec(CENTRAL_ID, train, None, tuple(c for c in train if c in mm)))
        specs.extend(ClientSpec(c, (), c, val_source=c if val else None) for c in with_gt)
        population: tuple[str, ...] = (CENTRAL_ID,)
    else:
        evaluated = set(with_gt)
        specs.extend(ClientSpec(c, (c,), c if c in evaluated else None, (c,) if c in mm else (),
                                c if val and c in evaluated else None) for c in train)
        population = train
    specs.extend(ClientSpec(c, (), c) for c in unseen)
    return ClientPlan(tuple(specs), population, tuple(with_gt), unseen, tuple(with_gt) if pop is not None else None)
