"""The server actor: runs the pure round loop with its clients as Ray actors."""
from __future__ import annotations

import logging
from typing import Any

import ray

from fedrsu import tracking_schema as S
from fedrsu.config import ExperimentConfig
from fedrsu.experiment import Experiment

from actors.placement import Placement
from actors.ray_executor import RayExecutor
from actors.resources import TrialResources
from actors.round_log import record_dict, summary_line

log = logging.getLogger("fedrsu.server")


@ray.remote
class ServerActor:
    """The trial's server: its client actors take the CPU, GPU and memory of ``res``'s client
    bundles; each client's device is logged once when they have started (``fedrsu.clients``)."""

    def __init__(self, cfg: ExperimentConfig, res: TrialResources, placement: Placement | None = None):
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        self.exp = Experiment(cfg, lambda plan, c: RayExecutor(plan, c, res.client_cpus, res.torch_threads, placement,
                                                               client_gpus=res.client_gpus,
                                                               client_memory=res.client_memory))

    def info(self) -> dict[str, Any]:
        ex = self.exp.executor
        return {"clients": ex.refresh_info(), "startup_s": self.exp.startup_s, "population": list(self.exp.plan.population),
                "restores": list(ex.restores), "round": self.exp.state.round}

    def done(self) -> bool:
        return self.exp.done

    def step(self) -> dict[str, Any]:
        return self.step_record()[0]

    def step_record(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Run the next round; its metrics and its participation record (logged here too)."""
        before = len(self.exp.executor.restores)
        metrics = self.exp.step()
        record = self.exp.last_record
        log.info(summary_line(record))
        return metrics, record_dict(record, self.exp.executor.restores[before:])

    def last_record(self):
        return self.exp.last_record

    def weight_puts(self) -> int:
        return self.exp.executor.puts

    def checkpoint(self) -> dict[str, Any]:
        return self.exp.checkpoint()

    def restore(self, ckpt: dict[str, Any]) -> None:
        self.exp.restore(ckpt)

    def global_params(self):
        return self.exp.state.params

    def final_models(self) -> dict[str, Any]:
        """What a finished run keeps: the global model, or (Local: no global model) each client's personal one."""
        if self.exp.algorithm.upload == "none":
            return {S.client_model(c): p for c, p in self.exp.executor.personal_params(list(self.exp.plan.population)).items()}
        return {S.GLOBAL_MODEL: self.exp.state.params}

    def close(self) -> None:
        self.exp.close()
