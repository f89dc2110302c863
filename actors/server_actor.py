"""The server actor: runs the pure round loop with its clients as Ray actors."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import ray

from fedrsu.common import tracking_schema as S
from fedrsu.config import ExperimentConfig
from fedrsu.fl.experiment import Experiment
from fedrsu.sceneflow.model import initial_model
from fedrsu.fl.client import FLClient
from fedrsu.fl.wire import ClientFailure

from actors.placement import Placement
from actors.ray_executor import RayExecutor
from actors.resources import TrialResources
from actors.round_log import record_dict, summary_line

log = logging.getLogger("fedrsu.server")
VERBOSE_ENV = "FEDRSU_VERBOSE"  # set (to 1) by ``python -m fedrsu.sweep --verbose``: the round and device lines are logged


def final_models(exp: Experiment) -> dict[str, Any]:
    """What a finished run keeps: the global model, or (Local: no global model) each client's personal one
    (a client that never trained has none); an algorithm that personalises keeps both: the global model and,
    for each client, the model its personalised metrics score, built by the client from the global model
    (``FLClient.evaluated_params``: Ditto's and pFedMe's personal model, FedPer's and FedRep's own head on the
    global body, +FT's fine-tuned model). A client whose call fails is left out (and named in the log). A
    population of virtual RSUs (``data.population``) keeps the personal models of its evaluated subset only
    (``plan.seen``), not one per RSU."""
    alg = exp.algorithm
    population = list(exp.plan.seen if exp.cfg.data.population is not None else exp.plan.population)
    if alg.upload == "none":
        got = exp.executor.personal_params(population)
    elif alg.personalizes:
        got = exp.executor.client_call(population, FLClient.evaluated_params.__name__,
                                       {c: (exp.state.params,) for c in population})
    else:
        got = {}
    failed = {c: v.reason for c, v in got.items() if isinstance(v, ClientFailure)}
    if failed:
        log.warning("final models: no model from %s", failed)
    personal = {S.client_model(c): p for c, p in got.items() if p is not None and c not in failed}
    if alg.upload == "none":
        return personal
    return {S.GLOBAL_MODEL: exp.state.params, **personal}


@dataclass
class StepReport:
    """One round, as the server actor reports it to its trial."""

    metrics: dict[str, Any]  # the round's flat metrics (and its participants entry)
    record: dict[str, Any]  # its participation record (actors.round_log.record_dict)
    tables: dict[str, str]  # the run's client-failure and dropped-client tables so far (artifact path -> CSV)
    done: bool  # the run is over (every round ran, or its round protocol ended it): the trial stops here


@ray.remote
class ServerActor:
    """The trial's server: its client actors take the CPU, GPU and memory of ``res``'s client
    bundles; ``clients``: those actors, started by the caller (``actors.launch.start_server``), else
    started here. Each client's device is logged once when they have started (``fedrsu.clients``).

    A run that cannot start (bad data, a client actor that cannot start, a config its algorithm refuses)
    does not fail this actor's construction: the error is kept and raised by every call, so the trial
    gets it as the exception it is (with its ``deterministic`` flag), not as a text."""

    def __init__(self, cfg: ExperimentConfig, res: TrialResources, placement: Placement | None = None,
                 clients: list[Any] | None = None):
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        # fedrsu's per-round and per-client lines (also in MLflow: rounds/round_NNNN.json) only when asked
        logging.getLogger("fedrsu").setLevel(logging.INFO if os.environ.get(VERBOSE_ENV, "") not in ("", "0")
                                             else logging.WARNING)
        self._exp: Experiment | None = None
        self._start_error: Exception | None = None
        try:
            self._exp = Experiment(cfg, lambda plan, c: RayExecutor(
                plan, c, res.client_cpus, res.torch_threads, placement, client_gpus=res.client_gpus,
                client_memory=res.client_memory, hosts=res.num_clients, started=clients), initial_model)
        except Exception as exc:  # noqa: BLE001 - raised by every call (see the class doc)
            self._start_error = exc

    @property
    def exp(self) -> Experiment:
        if self._start_error is not None:
            raise self._start_error
        return self._exp

    def info(self) -> dict[str, Any]:
        ex = self.exp.executor
        return {"clients": ex.refresh_info(), "startup_s": self.exp.startup_s, "population": list(self.exp.plan.population),
                "restores": list(ex.restores), "round": self.exp.state.round}

    def done(self) -> bool:
        return self.exp.done

    def step(self) -> dict[str, Any]:
        return self.step_report().metrics

    def step_report(self) -> StepReport:
        """Run the next round; its metrics, participation record (logged here too), the failure tables and
        whether the run is done."""
        before = len(self.exp.executor.restores)
        metrics = self.exp.step()
        record = self.exp.last_record
        log.info(summary_line(record))
        return StepReport(metrics, record_dict(record, self.exp.executor.restores[before:]),
                          self.exp.tables(), self.exp.done)

    def last_record(self):
        return self.exp.last_record

    def weight_puts(self) -> int:
        return self.exp.executor.puts

    def checkpoint(self) -> dict[str, Any]:
        return self.exp.checkpoint()

    def restore(self, ckpt: dict[str, Any], allowed_changes: tuple[str, ...] = ()) -> None:
        self.exp.restore(ckpt, allowed_changes)

    def global_params(self):
        return self.exp.state.params

    def final_models(self) -> dict[str, Any]:
        return final_models(self.exp)

    def close(self) -> None:
        if self._exp is not None:
            self._exp.close()
