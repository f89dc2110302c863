"""Start a run's server actor inside a placement group that reserves all its actors.

Inside a Tune trial the trial's own group is used; anywhere else (tests, scripts, benches)
a group is created here. The actors ask for what their bundles hold: CPUs, their GPU share
(``num_gpus``) and their memory. Either way the group must be placed before anything starts, so
resources that cannot fit fail fast with :class:`ResourceError` instead of pending.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator

import ray
from ray.util.placement_group import PlacementGroup, placement_group, remove_placement_group

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ExperimentConfig
from fedrsu.fl.experiment import Experiment
from fedrsu.sceneflow.model import initial_model
from fedrsu.fl.plan import plan_clients

from actors.client_actor import ClientHostActor
from actors.hosting import host_count, preloads
from actors.local_ray import init_local_ray
from actors.placement import Placement, current_placement
from actors.ray_executor import RayExecutor, host_groups, start_hosts
from actors.resources import ResourceError, TrialResources, derive_resources
from actors.server_actor import ServerActor


def _node_resource(name: str) -> list[float]:
    """Resource ``name`` of each live node of the connected Ray cluster (same order every call)."""
    return [float(n["Resources"].get(name, 0.0)) for n in ray.nodes() if n.get("Alive")]


def node_cpus() -> list[float]:
    return _node_resource("CPU")


def node_gpus() -> list[float]:
    """GPUs of each live node, aligned with :func:`node_cpus` (zeros on a CPU cluster)."""
    return _node_resource("GPU")


def node_memory() -> list[float]:
    """Bytes of Ray's ``memory`` resource of each live node, aligned with :func:`node_cpus`."""
    return _node_resource("memory")


def num_clients(cfg: ExperimentConfig) -> int:
    """The trial's clients (client specs: training and evaluation-only)."""
    return len(plan_clients(cfg, build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)).specs)


def num_client_actors(cfg: ExperimentConfig, cpus: list[float], gpus: list[float] | None = None) -> int:
    """The trial's client actors on nodes with ``cpus`` / ``gpus`` (``runtime.clients_per_actor``, :mod:`actors.hosting`)."""
    return host_count(cfg, num_clients(cfg), cpus, gpus)


def trial_resources(cfg: ExperimentConfig, cpus: list[float] | None = None, gpus: list[float] | None = None,
                    memory: list[float] | None = None) -> TrialResources:
    """The trial's resources on the given nodes; without ``cpus``, on the connected cluster's
    nodes (their CPUs, GPUs and memory)."""
    if cpus is None:
        cpus, gpus, memory = node_cpus(), node_gpus(), node_memory()
    return derive_resources(cfg, num_client_actors(cfg, cpus, gpus), cpus, gpus, memory)


@dataclass
class ServerHandle:
    actor: ray.actor.ActorHandle
    resources: TrialResources
    placement: Placement
    own_group: PlacementGroup | None  # created here (removed by ``stop``)
    clients: list[ray.actor.ActorHandle] = field(default_factory=list)  # its client actors, started here

    def stop(self) -> None:
        try:
            ray.get(self.actor.close.remote(), timeout=60)
        except Exception:  # noqa: BLE001 - the actor may already be dead; we are tearing down
            pass
        ray.kill(self.actor)
        for a in self.clients:  # started here, so they outlive a dead server: killed with it
            ray.kill(a, no_restart=True)
        if self.own_group is not None:
            remove_placement_group(self.own_group)


def create_placement(res: TrialResources, ready_timeout_s: float = 60.0) -> Placement:
    """A placement group for the server and client bundles of ``res`` (outside Tune), placed or
    a :class:`ResourceError` within ``ready_timeout_s``; remove it with ``remove_placement_group``."""
    group = placement_group(res.bundles[1:], strategy=res.strategy)
    ready, _ = ray.wait([group.ready()], timeout=ready_timeout_s)
    if not ready:
        remove_placement_group(group)
        raise ResourceError(f"placement group {res.bundles[1:]} could not be placed within {ready_timeout_s:g} s")
    return Placement(group, 0, tuple(range(1, res.num_clients + 1)))


def start_client_hosts(cfg: ExperimentConfig, res: TrialResources, placement: Placement,
                       actor_class: Any = ClientHostActor) -> list[ray.actor.ActorHandle]:
    """The trial's client actors (``actor_class``), created at once in ``placement``'s client bundles (a
    :class:`RayExecutor` takes them as ``started``): their processes import torch and build their clients while
    the caller goes on."""
    plan = plan_clients(cfg, build_algorithm(cfg.fl.algorithm, cfg.fl.hparams))
    preload = preloads(cfg, len(plan.specs), res.num_clients)
    return start_hosts(actor_class, host_groups(plan, res.num_clients, preload), cfg, res.client_cpus,
                       res.torch_threads, placement, client_gpus=res.client_gpus, client_memory=res.client_memory,
                       preload=preload)


def start_server(cfg: ExperimentConfig, res: TrialResources | None = None, ready_timeout_s: float = 60.0,
                 name: str | None = None) -> ServerHandle:
    """The run's server actor (named ``name`` if given) and its client actors, in the caller's placement
    group or in one created here. All start at once (the server takes the running client actors), so a
    trial pays one actor start-up, not the server's and then its clients'."""
    res = res or trial_resources(cfg)
    placement = current_placement(res)
    own = None
    if placement is None:
        placement = create_placement(res, ready_timeout_s)
        own = placement.group
    clients = start_client_hosts(cfg, res, placement)  # now, next to the server's process instead of after it
    opts = {"num_cpus": res.server_cpus, "scheduling_strategy": placement.strategy(placement.server_bundle)}
    if res.server_gpus > 0:
        opts["num_gpus"] = res.server_gpus
    if res.server_memory > 0:
        opts["memory"] = res.server_memory
    if name is not None:
        opts["name"] = name
    actor = ServerActor.options(**opts).remote(cfg, res, placement, clients)
    return ServerHandle(actor, res, placement, own, clients)


@contextmanager
def local_server(cfg: ExperimentConfig, res: TrialResources | None = None, ready_timeout_s: float = 60.0,
                 executor_class: type[RayExecutor] = RayExecutor, early_hosts: bool = True) -> Iterator[Experiment]:
    """An :class:`Experiment` in this process whose clients are Ray actors (this process is the
    server): for benches, tests and notebooks. The actors and the placement group go away on exit.
    ``executor_class``: a :class:`RayExecutor` subclass that starts the actors its own way. Without a
    connected Ray, a local one (127.0.0.1, token authentication: :mod:`actors.local_ray`; lean: no autoscaler or
    log monitor) runs for the block."""
    if ray.is_initialized():
        with _server(cfg, res, ready_timeout_s, executor_class, early_hosts) as exp:
            yield exp
        return
    init_local_ray(lean=True, include_dashboard=False, log_to_driver=False)
    try:
        with _server(cfg, res, ready_timeout_s, executor_class, early_hosts) as exp:
            yield exp
    finally:
        ray.shutdown()


@contextmanager
def _server(cfg: ExperimentConfig, res: TrialResources | None, ready_timeout_s: float,
            executor_class: type[RayExecutor], early_hosts: bool) -> Iterator[Experiment]:
    res = res or trial_resources(cfg)
    placement = create_placement(res, ready_timeout_s)
    exp = None
    # RayExecutor's own actors start before the initial model is built here (Experiment builds it before its
    # executor): their torch imports and data loading overlap this process's model building
    started = (start_client_hosts(cfg, res, placement, executor_class.actor_class)
               if early_hosts and executor_class._start_actors is RayExecutor._start_actors else None)
    try:
        exp = Experiment(cfg, lambda plan, c: executor_class(plan, c, res.client_cpus, res.torch_threads, placement,
                                                             client_gpus=res.client_gpus, client_memory=res.client_memory,
                                                             hosts=res.num_clients, started=started),
                         initial_model)
        yield exp
    finally:
        if exp is not None:
            exp.close()
        elif started:  # the experiment failed to build: its actors were never handed over
            for actor in started:
                ray.kill(actor, no_restart=True)
        remove_placement_group(placement.group)
