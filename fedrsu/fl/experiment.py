"""One FL run: the server side of the system, independent of where clients execute.

``Experiment`` owns the global weights, the server optimizer and hook state, runs the
round loop and the evaluation protocol, and checkpoints all of it (plus every client's
personal state). Where the clients run is the ``executor_factory``'s business: the Ray
server actor passes a Ray executor, :func:`fedrsu.runs.in_process.in_process_experiment` runs
the RSU clients in this process. What the model is, is ``initial_model``'s
(:func:`fedrsu.sceneflow.model.initial_model` for scene flow). The server side never imports
the client side, nor the task.

A client that keeps failing fails the run (:class:`fedrsu.fl.round.ClientFailures`); the tally grows
round by round and is part of the checkpoint. Every run loop (the Tune trial, the in-process run, the
Python API) asks :attr:`Experiment.done` whether to run another round, so a round protocol's own end
(a DP budget, ``fl.privacy.dp.on_target: stop``) ends every path at the same round.
"""
from __future__ import annotations

import copy
import time
from typing import Any, Callable, Iterator

from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithm import Algorithm
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.fl.asynchronous import AsyncServer, check_async
from fedrsu.fl.checkpoint_weights import expand_weights, pool_weights
from fedrsu.fl.compression.transport import CompressingExecutor, check_compression
from fedrsu.config import ExperimentConfig
from fedrsu.fl.evaluate import evaluate_models
from fedrsu.fl.execution import ClientExecutor
from fedrsu.common.params import Params
from fedrsu.fl.participation import clients_per_round
from fedrsu.fl.plan import ClientPlan, plan_clients
from fedrsu.fl.privacy import check_algorithm, check_population
from fedrsu.fl.privacy.server import PrivateAggregation
from fedrsu.fl.protocol import PlainProtocol, RoundProtocol
from fedrsu.fl.round import ClientFailures, RoundRecord, ServerState, run_round
from fedrsu.common.rng_state import rng_state, set_rng_state
from fedrsu.fl.server_opt import ServerOptimizer
from fedrsu.fl.traces import trace_book

ExecutorFactory = Callable[[ClientPlan, ExperimentConfig], ClientExecutor]
InitialModel = Callable[[ExperimentConfig], tuple[Params, set[str]]]  # the global model's first weights, and which train
CHECKPOINT_FORMAT = 4  # 4: the client-failure tally; 3: received weights pooled (fedrsu.fl.checkpoint_weights); 2: one copy per client
READABLE_FORMATS = (2, 3, 4)
RESUMABLE_CHANGES = ("name", "runtime", "fl.rounds", "fl.max_client_failure_share", "eval.")  # may differ between a checkpoint and the run restoring it


class CheckpointError(ValueError):
    """A checkpoint does not belong to this experiment (other config, other format)."""


def config_differences(a: dict[str, Any], b: dict[str, Any], allowed: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two config dicts, ignoring resumable ones and ``allowed``."""
    from fedrsu.common.configtools import flatten

    fa, fb = flatten(a), flatten(b)
    keys = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
    keys = [k for k in keys if not any(o.startswith(k + ".") for o in keys)]  # {} against filled sections
    free = (*RESUMABLE_CHANGES, *allowed)
    return [k for k in keys if not any(k == r or k.startswith(r if r.endswith(".") else r + ".") for r in free)]


def round_protocol(cfg: ExperimentConfig, algorithm: Algorithm, population: int) -> RoundProtocol:
    """The run's round protocol (:mod:`fedrsu.fl.protocol`): ``fl.privacy``'s mechanism, after checking it fits
    the algorithm and the population, or the plain one when it is off."""
    priv = cfg.fl.privacy
    check_algorithm(priv, cfg.fl.algorithm, algorithm.averages_uploads)
    if not priv.enabled:
        return PlainProtocol()
    check_population(priv, population, clients_per_round(population, cfg.fl.participation))
    return PrivateAggregation(priv, population, cfg.fl.participation, cfg.fl.rounds, cfg.seed,
                              cfg.fl.stragglers.sampling_factor)


class Experiment:
    def __init__(self, cfg: ExperimentConfig, executor_factory: ExecutorFactory, initial_model: InitialModel):
        self.cfg = cfg
        self.algorithm: Algorithm = build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
        self.plan = plan_clients(cfg, self.algorithm)
        check_async(cfg.fl.mode, cfg.fl.algorithm, self.algorithm)
        self.trace = trace_book(cfg.fl.stragglers, cfg.seed)  # availability and bandwidth over time (or None)
        self.protocol = round_protocol(cfg, self.algorithm, len(self.plan.population))
        self.failures = ClientFailures(cfg.fl.max_client_failure_share, cfg.fl.rounds)
        params, trainable = initial_model(cfg)
        self.state = ServerState(params=params, optimizer=ServerOptimizer(self.algorithm.server_opt, params, trainable))
        codecs = check_compression(cfg.fl.compression, self.algorithm)  # None: nothing is compressed
        t0 = time.perf_counter()
        self.executor = executor_factory(self.plan, cfg)
        self.startup_s = time.perf_counter() - t0
        # fl.compression is the transport's: the executor's fits cross encoded and arrive decoded
        self.wire = None if codecs is None else CompressingExecutor(self.executor, codecs, cfg.seed)
        if self.wire is not None:
            self.executor = self.wire
        self.async_server = (AsyncServer(cfg.fl.async_, cfg.fl.stragglers, self.plan.population, cfg.seed, self.algorithm,
                                         self.executor, self.state, self.trace) if cfg.fl.mode == "async" else None)
        self.history: list[dict[str, Any]] = []
        self.last_record: RoundRecord | None = None

    @property
    def done(self) -> bool:
        """Every round has run, or the round protocol ends the run first (``fl.privacy.dp.on_target: stop``:
        the next round would spend past the budget)."""
        return self.state.round >= self.cfg.fl.rounds or self.protocol.stops_before(self.state.round)

    def step(self) -> dict[str, Any]:
        """Run the next round (and evaluation when due); return its flat metrics (and, not a metric, its
        :data:`~fedrsu.common.tracking_schema.PARTICIPANTS`). Raises :class:`~fedrsu.fl.round.ClientFailuresError`
        (the state stays at the round before) when a client has failed too many of its rounds."""
        if self.async_server is not None:  # fl.mode async: one server step of the buffered updates
            record = self.async_server.step(self.state, self.failures)
        else:
            record = run_round(self.state, self.algorithm, self.executor, self.plan.population,
                               seed=self.cfg.seed, participation=self.cfg.fl.participation,
                               stragglers=self.cfg.fl.stragglers, failures=self.failures, protocol=self.protocol,
                               trace=self.trace, wire=self.wire)
        self.last_record = record
        metrics: dict[str, Any] = {S.ROUND: record.round, **record.metrics(), S.PARTICIPANTS: record.participants()}
        if self.state.round % self.cfg.fl.eval_every == 0 or self.done:
            t0 = time.perf_counter()
            metrics.update(evaluate_models(self.executor, self.algorithm, self.plan, self.state.params))
            metrics[S.TIME_EVAL_S] = time.perf_counter() - t0
        self.history.append(metrics)
        return metrics

    def rounds(self) -> Iterator[dict[str, Any]]:
        while not self.done:
            yield self.step()

    def run(self) -> list[dict[str, Any]]:
        for _ in self.rounds():
            pass
        return self.history

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> dict[str, Any]:
        """Everything a run needs to continue: server weights, optimizer and hook state, every
        client's personal state, the RNG states, the metric history and the config it belongs
        to. A deep copy, so the running experiment never mutates it."""
        s = self.state
        asynchronous = self.async_server.state_dict() if self.async_server is not None else None  # takes in-flight results first
        clients, pool = pool_weights(self.executor.get_client_states())
        return copy.deepcopy({
            "format": CHECKPOINT_FORMAT, "config": self.cfg.to_dict(),
            "round": s.round, "params": s.params, "optimizer": s.optimizer.state_dict(), "hook_state": s.hook_state,
            "broadcast": s.broadcast, "sim_clock_s": s.sim_clock_s, "clients": clients, "weight_pool": pool,
            "history": self.history, "failures": self.failures.state_dict(), "rng": rng_state(),
            "async": asynchronous,
        })

    def restore(self, ckpt: dict[str, Any], allowed_changes: tuple[str, ...] = ()) -> None:
        """Continue from ``ckpt``; raises :class:`CheckpointError` if it is another experiment's. ``allowed_changes``:
        config keys that may differ (a population-based-training clone takes a donor's checkpoint with its own,
        perturbed, searched values)."""
        if ckpt.get("format", CHECKPOINT_FORMAT) not in READABLE_FORMATS:
            raise CheckpointError(f"checkpoint format {ckpt.get('format')} is not one of {READABLE_FORMATS}")
        if "config" in ckpt:
            diff = config_differences(ckpt["config"], self.cfg.to_dict(), allowed_changes)
            if diff:
                raise CheckpointError(f"checkpoint of round {ckpt['round']} belongs to another config; differing keys: {', '.join(diff[:10])}")
        s = self.state
        ckpt = copy.deepcopy(ckpt)
        s.round, s.params, s.hook_state, s.broadcast = ckpt["round"], ckpt["params"], ckpt["hook_state"], ckpt["broadcast"]
        s.sim_clock_s = ckpt.get("sim_clock_s", 0.0)
        s.optimizer.load_state_dict(ckpt["optimizer"])
        self.executor.set_client_states(expand_weights(ckpt["clients"], ckpt.get("weight_pool", [])))
        self.history = list(ckpt.get("history", []))
        share, rounds = self.cfg.fl.max_client_failure_share, self.cfg.fl.rounds
        self.failures = (ClientFailures.from_state(ckpt["failures"], share, rounds) if "failures" in ckpt
                         else ClientFailures.from_history(self.history, share, rounds))
        if self.async_server is not None and ckpt.get("async") is not None:
            self.async_server.load_state(ckpt["async"])
        if "rng" in ckpt:
            set_rng_state(ckpt["rng"])

    def tables(self) -> dict[str, str]:
        """The run's tables so far (artifact path -> CSV): the client-failure and dropped-client tables and, in
        ``fl.mode: async``, the staleness histogram."""
        out = self.failures.tables()
        if self.async_server is not None:
            out[S.STALENESS_TABLE] = self.async_server.staleness_table()
        return out

    def close(self) -> None:
        self.executor.close()
