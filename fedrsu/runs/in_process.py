"""A whole FL run in this process: the server side with RSU clients as plain objects.

What the Ray server actor does with client actors, this module does with
:class:`fedrsu.rsu.client.RSUClient` objects called one after the other: deterministic,
debuggable, and the reference the Ray executor is tested against (same seed, same results).
"""
from __future__ import annotations

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ExperimentConfig
from fedrsu.fl.execution import InProcessExecutor
from fedrsu.fl.experiment import Experiment
from fedrsu.sceneflow.model import initial_model
from fedrsu.fl.plan import ClientPlan
from fedrsu.rsu.client import RSUClient


def in_process_executor(plan: ClientPlan, cfg: ExperimentConfig) -> InProcessExecutor:
    """Every client of ``plan`` as an :class:`RSUClient` in this process."""
    algorithm = build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
    return InProcessExecutor({s.client_id: RSUClient(s, cfg, algorithm) for s in plan.specs})


def in_process_experiment(cfg: ExperimentConfig) -> Experiment:
    """``cfg``'s run with its clients in this process: ``in_process_experiment(cfg).run()``."""
    return Experiment(cfg, in_process_executor, initial_model)
