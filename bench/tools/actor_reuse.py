"""Client actors reused across runs: a test and bench tool, not a production executor mode.

Starting a client actor costs a worker process and its imports (seconds each on a 2-core
machine). The algorithm tests (``tests/test_runtime_algorithms.py``, one run per registered
algorithm) and ``bench/runtime.py`` (start-up vs reuse, window vs all-at-once) pay that once:
they start *reconfigurable* client actors, then run further experiments on the same processes,
each actor reconfigured in place as a fresh client of the new run.

- :data:`ReconfigurableClientActor`: the production client actor plus :meth:`reconfigure`;
- :class:`ReusableActorsExecutor`: :class:`~actors.ray_executor.RayExecutor` starting those;
- :class:`ReusingExecutor`: a RayExecutor on given running actors, which it reconfigures for
  its run (again after an actor's restart: a restarted actor comes back as the client it was
  created as) and leaves running on :meth:`~ReusingExecutor.close` (the actors keep the CPUs,
  GPU share and memory they were started with; ``client_gpus`` only sets the fit window);
- :func:`reusable_local_server` / :func:`reusing_local_server`: ``actors.launch.local_server``
  with either executor.

Tests import it as ``bench.tools.actor_reuse`` (``tests/conftest.py`` puts the repository root on
``sys.path``), bench scripts as ``tools.actor_reuse`` (their folder is on the path, as for
``tools.proctree``). Ray ships this module's classes to the workers by value, so the workers
need not import it under either name.
"""
from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator

import ray
import ray.cloudpickle

from fedrsu.config import ExperimentConfig
from fedrsu.fl.experiment import Experiment
from fedrsu.sceneflow.model import initial_model
from fedrsu.fl.plan import ClientPlan, ClientSpec

from actors.client_actor import ClientHostProcess
from actors.launch import local_server, trial_resources
from actors.placement import Placement
from actors.ray_executor import RayExecutor
from actors.resources import TrialResources

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class ReconfigurableClientProcess(ClientHostProcess):
    def reconfigure(self, specs: tuple[ClientSpec, ...], cfg: ExperimentConfig, torch_threads: int,
                    preload: bool = True) -> None:
        """Become a fresh host of other clients of another run in this same process (no new worker, no imports)."""
        self._configure(specs, cfg, torch_threads, preload)
        self.restored = set(self.specs)


ReconfigurableClientActor = ray.remote(ReconfigurableClientProcess)


class ReusableActorsExecutor(RayExecutor):
    """A RayExecutor whose actors a :class:`ReusingExecutor` can take over afterwards."""

    actor_class = ReconfigurableClientActor


class ReusingExecutor(RayExecutor):
    """A RayExecutor on running :data:`ReconfigurableClientActor` actors (the first
    ``len(self.host_specs)`` of ``actors``), reconfigured for this run; :meth:`close` leaves them running."""

    def __init__(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                 actors: list[ray.actor.ActorHandle], client_gpus: float = 0.0, hosts: int | None = None):
        self._pool = list(actors)
        super().__init__(plan, cfg, client_cpus, torch_threads, placement=None, client_gpus=client_gpus, hosts=hosts)

    def _start_actors(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                      placement: Placement | None) -> list[ray.actor.ActorHandle]:
        if len(self._pool) < len(self.host_specs):
            raise ValueError(f"{len(self._pool)} actors to reuse for {len(self.host_specs)} client actors")
        self._configs = [(group, cfg, torch_threads, self.preload) for group in self.host_specs]
        hosts = self._pool[: len(self.host_specs)]
        ray.get([a.reconfigure.remote(*conf) for a, conf in zip(hosts, self._configs)])  # fresh clients of this run
        return hosts

    def _on_host_restarted(self, host: int) -> None:
        self.hosts[host].reconfigure.remote(*self._configs[host])  # a restart undid it; runs before the restores

    def close(self) -> None:
        """Forget the actors; they keep running for the next run (their owner kills them)."""
        self.hosts.clear()
        self.actors.clear()


def reusable_local_server(cfg: ExperimentConfig, res: TrialResources | None = None, ready_timeout_s: float = 60.0):
    """``actors.launch.local_server`` whose client actors are reconfigurable: pass
    ``list(exp.executor.hosts)`` to :func:`reusing_local_server` before leaving it."""
    return local_server(cfg, res, ready_timeout_s, executor_class=ReusableActorsExecutor)


@contextmanager
def reusing_local_server(cfg: ExperimentConfig, actors: list[ray.actor.ActorHandle],
                         res: TrialResources | None = None) -> Iterator[Experiment]:
    """An :class:`Experiment` in this process on running reconfigurable client ``actors``
    (they stay where they are placed, and keep running on exit)."""
    res = res or trial_resources(cfg)
    exp = None
    try:
        exp = Experiment(cfg, lambda plan, c: ReusingExecutor(plan, c, res.client_cpus, res.torch_threads, actors,
                                                              client_gpus=res.client_gpus, hosts=res.num_clients),
                         initial_model)
        yield exp
    finally:
        if exp is not None:
            exp.close()
