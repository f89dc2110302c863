"""Which clients a run has and what each holds, derived from the config and the algorithm.

Training clients train and (when their dataset has ground truth) are evaluated as *seen*
clients; held-out clients only evaluate (*unseen*, the Campus RSUs in the paper). Central
learning pools every training client's data into one client and keeps the seen clients as
evaluation-only clients, so the same evaluation protocol applies to every algorithm.
"""
from __future__ import annotations

from dataclasses import dataclass

from fedrsu.algorithm import Algorithm
from fedrsu.config import ExperimentConfig
from fedrsu.catalog import VEHICLE_CLIENTS, client_info

CENTRAL_ID = "central"


@dataclass(frozen=True)
class ClientSpec:
    client_id: str
    train_sources: tuple[str, ...]  # clients whose training split this client holds
    eval_source: str | None  # client whose test split this client holds
    multimodal_sources: tuple[str, ...] = ()  # sources whose static probability weights Chamfer

    @property
    def trains(self) -> bool:
        return bool(self.train_sources)


@dataclass(frozen=True)
class ClientPlan:
    specs: tuple[ClientSpec, ...]
    population: tuple[str, ...]  # training clients, in sampling order
    seen: tuple[str, ...]  # clients evaluated as seen (their eval_source trained)
    unseen: tuple[str, ...]

    def spec(self, client_id: str) -> ClientSpec:
        return next(s for s in self.specs if s.client_id == client_id)


def training_clients(cfg: ExperimentConfig) -> tuple[str, ...]:
    return tuple(cfg.data.clients) + VEHICLE_CLIENTS[: cfg.data.vehicle_clients]


def multimodal_clients(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The first M training clients that have cameras use the multi-modal loss."""
    cams = [c for c in training_clients(cfg) if client_info(c).camera]
    return tuple(cams[: cfg.loss.multimodal_clients])


def plan_clients(cfg: ExperimentConfig, algorithm: Algorithm) -> ClientPlan:
    train = training_clients(cfg)
    mm = set(multimodal_clients(cfg))
    with_gt = [c for c in train if client_info(c).has_gt]
    unseen = tuple(c for c in cfg.data.unseen_clients if client_info(c).has_gt)
    specs: list[ClientSpec] = []
    if algorithm.pooled_data:
        specs.append(ClientSpec(CENTRAL_ID, train, None, tuple(c for c in train if c in mm)))
        specs.extend(ClientSpec(c, (), c) for c in with_gt)
        population: tuple[str, ...] = (CENTRAL_ID,)
    else:
        specs.extend(ClientSpec(c, (c,), c if c in with_gt else None, (c,) if c in mm else ()) for c in train)
        population = train
    specs.extend(ClientSpec(c, (), c) for c in unseen)
    return ClientPlan(tuple(specs), population, tuple(with_gt), unseen)
