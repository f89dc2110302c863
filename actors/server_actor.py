"""The server actor: runs the pure round loop with its clients as Ray actors."""
from __future__ import annotations

import logging
import os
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
VERBOSE_ENV = "FEDRSU_VERBOSE"  # set (to 1) by ``python -m fedrsu.sweep --verbose``: the round and device lines are logged


def final_models(exp: Experiment) -> dict[str, Any]:
    """What a finished run keeps: the global model, or (Local: no global model) each client's personal one;
    an algorithm that personalises and keeps a global model too (Ditto, pFedMe) keeps both. A client that
    keeps no full personal model (FedPer, FedRep, fine-tuning) is left out."""
    alg = exp.algorithm
    personal = {}
    if alg.upload == "none" or alg.personalizes:
        got = exp.executor.personal_params(list(exp.plan.population))
        personal = {S.client_model(c): p for c, p in got.items() if p is not None}
    if alg.upload == "none":
        return personal
    return {S.GLOBAL_MODEL: exp.state.params, **personal}


@ray.remote
class ServerActor:
    """The trial's server: its client actors take the CPU, GPU and memory of ``res``'s client
    bundles; each client's device is logged once when they have started (``fedrsu.clients``)."""

    def __init__(self, cfg: ExperimentConfig, res: TrialResources, placement: Placement | None = None):
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        # fedrsu's per-round and per-client lines (also in MLflow: rounds/round_NNNN.json) only when asked
        logging.getLogger("fedrsu").setLevel(logging.INFO if os.environ.get(VERBOSE_ENV, "") not in ("", "0")
                                             else logging.WARNING)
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
        return final_models(self.exp)

    def close(self) -> None:
        self.exp.close()
