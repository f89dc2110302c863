"""Asynchronous FL on the simulated clock (``fl.mode: async``): FedBuff (Nguyen et al., AISTATS 2022) and,
with a buffer of one, FedAsync (Xie et al., 2019).

Clients train concurrently (``fl.async.concurrency`` at once), each on the global model version it started
from. :class:`AsyncClock` decides, from the seed and the config alone, who starts when and when each
finishes: a freed slot starts a client drawn uniformly from the idle ones that are available (the
latency profile's availability, one seeded draw per try), which finishes at start + download + its
local work at its profile's (jittered) speed + upload, the timing model of :mod:`fedrsu.fl.stragglers`.
:class:`AsyncServer` takes the arrivals in simulated-finish order: an update that missed more than
``max_staleness`` server steps is dropped; the others fill a buffer, and once ``buffer_size`` have
arrived the server steps: each buffered update's change from the version it started from is weighted
by the staleness function (``fl.async.staleness``), the algorithm's sample-weighted mean of the
resulting models goes through its server optimizer (FedAvgM's momentum, FedAdam's moments), scaled by
``server_lr``, and the freed slots start on the new version. One server step is one "round" of the run:
``fl.rounds`` of them, evaluated every ``fl.eval_every``.

Results depend only on the seed and the config: the executor only runs the fits
(:meth:`~fedrsu.fl.execution.ClientExecutor.submit_fit` when a client starts, its result taken with
:meth:`~fedrsu.fl.execution.ClientExecutor.fit_result` when its simulated finish comes up), so the Ray
executor keeps every in-flight fit running on real workers while the arrivals are applied in simulated
order, and gives the in-process weights with any number of client actors. A checkpoint first takes the
result of every fit in flight (held, not applied), so a resumed run continues exactly.
"""
from __future__ import annotations

import heapq
import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import numpy as np

from fedrsu.common import params as P
from fedrsu.common.configtools import ConfigError
from fedrsu.common import tracking_schema as S
from fedrsu.config.async_fl import AsyncConfig
from fedrsu.config.stragglers import StragglerConfig
from fedrsu.fl.algorithm import Algorithm
from fedrsu.fl.execution import ClientExecutor
from fedrsu.fl.round import AllClientsFailed, ClientFailures, ServerState, apply_server_hooks
from fedrsu.fl.traces import TraceBook
from fedrsu.fl.wire import ClientFailure, ClientUpdate


MAX_WAITS = 100000  # ticks the clock waits with nobody in flight before the run is declared stuck


@dataclass
class Flight:
    """One fit on the simulated clock."""

    key: int  # its dispatch number, unique in the run (the executor's handle of the fit)
    client: str
    version: int  # the global version it trains from
    round_idx: int  # the client's own fit count: its batches' random stream (its k-th fit is sync round k's)
    start_s: float
    finish_s: float  # when it arrives, or (offline) when it goes off line, undelivered
    offline: bool = False  # fl.stragglers.trace: it goes off line before it would finish (never run)


@dataclass
class _Speed:
    """A client's timing on the clock, fixed per run: seconds to download and upload the model, per
    mini-batch, its availability and compute jitter, and its mini-batches per fit."""

    down_s: float
    up_s: float
    step_s: float
    availability: float
    jitter: float
    steps: int


class AsyncClock:
    """Who trains when: starts, finishes and the clock, from the seed alone (one random stream per run)."""

    def __init__(self, strag: StragglerConfig, population: Sequence[str], concurrency: int, seed: int,
                 steps_of: Callable[[str], int], model_bytes: int, trace: TraceBook | None = None):
        self.strag, self.concurrency, self.steps_of, self.model_bytes = strag, concurrency, steps_of, model_bytes
        self.trace = trace
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA5F1]))
        self.clock_s = 0.0
        self.next_key = 0
        self.idle: list[str] = list(population)  # order matters (draws index it): kept in the checkpoint
        self._pos = {c: i for i, c in enumerate(self.idle)}
        self.flights: dict[int, Flight] = {}
        self._heap: list[tuple[float, int]] = []
        self.fits: dict[str, int] = {}  # fits started per client
        self._speeds: dict[str, _Speed] = {}
        self.tick_s = min([p.step_s for p in strag.profiles.values()] + [1.0])  # a wait when nobody can start

    # ---------------------------------------------------------------- clients
    def _speed(self, client: str) -> _Speed:
        sp = self._speeds.get(client)
        if sp is None:
            prof, bits = self.strag.profile(client), self.model_bytes * 8
            sp = _Speed(bits / (prof.down_mbps * 1e6), bits / (prof.up_mbps * 1e6), prof.step_s, prof.availability,
                        prof.jitter, self.steps_of(client))
            self._speeds[client] = sp
        return sp

    def _traced(self, client: str, sp: _Speed) -> _Speed:
        """``sp`` with the trace's bandwidth now (and, where the trace has the client's availability, no draw)."""
        bits, t = self.model_bytes * 8, self.clock_s
        availability = 1.0 if self.trace.has_availability(client) else sp.availability
        return _Speed(bits / (self.trace.mbps(client, "down_mbps", t) * 1e6), bits / (self.trace.mbps(client, "up_mbps", t) * 1e6),
                      sp.step_s, availability, sp.jitter, sp.steps)

    def _take_idle(self, i: int) -> str:
        """Remove and return idle client ``i`` (swap with the last: O(1))."""
        c, last = self.idle[i], self.idle[-1]
        self.idle[i], self._pos[last] = last, i
        self.idle.pop()
        del self._pos[c]
        return c

    def _work(self, sp: _Speed) -> tuple[int, float] | None:
        """This fit's mini-batches and seconds per mini-batch (jitter drawn) under the straggler policy; None
        when it cannot finish before ``deadline_s`` (then it is not started; ``partial``: it does what fits)."""
        step_s = sp.step_s * (float(np.exp(sp.jitter * self.rng.standard_normal())) if sp.jitter > 0 else 1.0)
        deadline = self.strag.deadline_s if self.strag.policy in ("deadline", "partial") else None
        if deadline is None or sp.down_s + sp.steps * step_s + sp.up_s <= deadline:
            return sp.steps, step_s
        if self.strag.policy == "partial":
            fit = int((deadline - sp.down_s - sp.up_s) / step_s + 1e-9)
            return (min(fit, sp.steps), step_s) if fit >= self.strag.min_steps else None
        return None

    def _try_start(self, version: int) -> tuple[Flight, int] | None:
        """Draw idle clients until one is available and can do its work (at most as many draws as idle
        clients): its flight and mini-batches."""
        for _ in range(len(self.idle)):
            i = int(self.rng.random() * len(self.idle))
            sp = self._speed(self.idle[i])
            until = math.inf
            if self.trace is not None:  # on line now (the trace, where it has the client), and for how long
                until = self.trace.online_until(self.idle[i], self.clock_s)
                if until is None:
                    continue
                sp = self._traced(self.idle[i], sp)
            if sp.availability < 1 and not self.rng.random() < sp.availability:
                continue
            work = self._work(sp)
            if work is None:
                continue
            steps, step_s = work
            client = self._take_idle(i)
            k = self.fits.get(client, 0)
            self.fits[client] = k + 1
            finish = self.clock_s + sp.down_s + steps * step_s + sp.up_s
            f = Flight(self.next_key, client, version, k, self.clock_s, min(finish, until), offline=until < finish)
            self.next_key += 1
            self.flights[f.key] = f
            heapq.heappush(self._heap, (f.finish_s, f.key))
            return f, steps
        return None

    def fill(self, version: int) -> list[tuple[Flight, int]]:
        """Start clients on ``version`` until ``concurrency`` are in flight: each new flight with its mini-batches.
        With nobody in flight and nobody able to start, the clock waits a tick and tries again."""
        out: list[tuple[Flight, int]] = []
        waited = 0
        while len(self.flights) < self.concurrency and self.idle:
            started = self._try_start(version)
            if started is not None:
                out.append(started)
                continue
            if self.flights:
                break  # the next arrival frees a client and the clock moves
            waited += 1
            if waited > MAX_WAITS:
                raise RuntimeError(f"no client could start in {MAX_WAITS} waits of {self.tick_s:g} simulated s "
                                   "(fl.stragglers: every client unavailable, or none can finish before deadline_s)")
            self.clock_s += self.tick_s
        return out

    def next_finish(self) -> float:
        """When the next flight finishes (inf when none is in flight)."""
        return self._heap[0][0] if self._heap else float("inf")

    def pop(self) -> Flight:
        """The flight that finishes first (ties: the earlier start); the clock moves to its finish and its
        client is idle again."""
        _, key = heapq.heappop(self._heap)
        f = self.flights.pop(key)
        self.clock_s = max(self.clock_s, f.finish_s)
        self._pos[f.client] = len(self.idle)
        self.idle.append(f.client)
        return f

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {"clock_s": self.clock_s, "next_key": self.next_key, "idle": list(self.idle), "fits": dict(self.fits),
                "flights": [asdict(f) for f in self.flights.values()], "rng": self.rng.bit_generator.state}

    def load_state(self, st: dict[str, Any]) -> None:
        self.clock_s, self.next_key, self.fits = st["clock_s"], st["next_key"], dict(st["fits"])
        self.idle = list(st["idle"])
        self._pos = {c: i for i, c in enumerate(self.idle)}
        self.flights = {f["key"]: Flight(**f) for f in st["flights"]}
        self._heap = sorted((f.finish_s, f.key) for f in self.flights.values())
        self.rng.bit_generator.state = st["rng"]


@dataclass
class Arrival:
    """An update that arrived and waits in the buffer."""

    flight: Flight
    update: ClientUpdate
    staleness: int  # server steps since its version


@dataclass
class AsyncRecord:
    """One server step of an asynchronous run (the round record of ``fl.mode: async``)."""

    round: int  # the server step (the version it made is round + 1)
    sampled: list[str]  # every arrival of the step (a client may arrive more than once)
    arrived: list[str]  # the updates the step applied
    dropped: dict[str, str]  # arrivals not applied: failed, or staler than max_staleness
    causes: dict[str, str]
    staleness: list[int]  # of each applied update
    loss: float
    loss_parts: dict[str, float]
    bytes_down: int
    bytes_up: int
    duration_s: float
    sim_duration_s: float
    sim_clock_s: float
    started: int = 0  # fits started during the step
    in_flight: int = 0  # fits in flight after it

    @property
    def asked(self) -> list[str]:
        return list(dict.fromkeys(self.sampled))

    @property
    def failed(self) -> dict[str, str]:
        return {c: why for c, why in self.dropped.items() if self.causes.get(c) != S.CAUSE_STALE}

    def participants(self) -> dict[str, Any]:
        return {"asked": self.asked, "dropped": dict(self.dropped), "causes": dict(self.causes)}

    def metrics(self) -> dict[str, float]:
        st = self.staleness
        return {
            S.TRAIN_LOSS: self.loss, **{S.train_part(k): v for k, v in self.loss_parts.items()},
            S.PARTICIPATION_SAMPLED: len(self.sampled), S.PARTICIPATION_ARRIVED: len(self.arrived),
            S.PARTICIPATION_DROPPED: len(self.dropped), S.PARTICIPATION_FAILED: len(self.failed),
            S.COMM_BYTES_DOWN: self.bytes_down, S.COMM_BYTES_UP: self.bytes_up, S.TIME_ROUND_S: self.duration_s,
            S.TIME_SIM_ROUND_S: self.sim_duration_s, S.TIME_SIM_CLOCK_S: self.sim_clock_s,
            S.ASYNC_STALENESS_MEAN: float(np.mean(st)) if st else float("nan"),
            S.ASYNC_STALENESS_MAX: float(max(st)) if st else float("nan"),
            S.ASYNC_STALE_DROPPED: float(sum(1 for c in self.causes.values() if c == S.CAUSE_STALE)),
            S.ASYNC_IN_FLIGHT: float(self.in_flight),
        }


class AsyncServer:
    """The server of an asynchronous run: the clock, the buffer of arrived updates, the versions in flight."""

    def __init__(self, cfg: AsyncConfig, strag: StragglerConfig, population: Sequence[str], seed: int,
                 algorithm: Algorithm, executor: ClientExecutor, state: ServerState, trace: TraceBook | None = None):
        self.cfg, self.algorithm, self.executor = cfg, algorithm, executor
        self.population = list(population)
        self.steps = state.planned_steps  # the run's cache: full local work per client
        self.model_bytes = P.nbytes(state.params)
        self.clock = AsyncClock(strag, self.population, cfg.concurrency, seed, self._steps_of, self.model_bytes, trace)
        self.buffer: list[Arrival] = []
        self.held: dict[int, ClientUpdate | ClientFailure] = {}  # results taken from the executor, not applied yet
        self.versions: dict[int, P.Params] = {}  # the weights of every version a flight trains from
        self.staleness_counts: dict[int, int] = {}  # applied updates per staleness (the run's histogram)

    def _steps_of(self, client: str) -> int:
        if client not in self.steps:
            self.steps.update(self.executor.planned_steps([client]))
        return self.steps[client]

    def _start(self, state: ServerState) -> tuple[int, int]:
        """Fill the free slots on the current version; the fits started and the bytes sent to them."""
        started, sent = self.clock.fill(state.round), 0
        for f, steps in started:
            if f.offline:  # goes off line before it would finish: nothing to run
                continue
            params = self.versions.setdefault(f.version, state.params)
            dist = self.algorithm.distribute(params, [f.client], state.hook_state, state.broadcast)
            sent += P.nbytes(dist.params_for(f.client)) + sum(P.nbytes(v) for v in dist.extras.values())
            self.executor.submit_fit(f.key, f.client, f.round_idx, dist, None if steps >= self.steps[f.client] else steps)
        return len(started), sent

    def _result(self, f: Flight) -> ClientUpdate | ClientFailure | None:
        if f.offline:
            return None
        return self.held.pop(f.key) if f.key in self.held else self.executor.fit_result(f.key)

    def _weighted(self, a: Arrival, current: P.Params) -> ClientUpdate:
        """``a``'s update as a model to average: its change from its version, weighted by the staleness function,
        added to the current weights (an update of the current version is its model as it is)."""
        if a.staleness == 0:
            return a.update
        w, base = self.cfg.weight(a.staleness), self.versions[a.flight.version]
        params = {k: (np.asarray(current[k]) + w * (np.asarray(v) - np.asarray(base[k]))).astype(np.asarray(v).dtype)
                  if P.is_float(v) else v for k, v in a.update.params.items()}
        return ClientUpdate(**{**a.update.__dict__, "params": params})

    def _apply(self, state: ServerState, arrivals: list[Arrival]) -> P.Params:
        """The server step: the algorithm's (sample-weighted) mean of the staleness-weighted models, scaled by
        ``server_lr``, through the server optimizer."""
        keys = frozenset(state.optimizer.keys)
        mean = self.algorithm.aggregate([self._weighted(a, state.params) for a in arrivals], state.params, keys)
        lr = self.cfg.server_lr
        if lr != 1.0:
            mean = {k: (np.asarray(state.params[k]) + lr * (np.asarray(v) - np.asarray(state.params[k]))).astype(
                np.asarray(v).dtype) if P.is_float(v) else v for k, v in mean.items()}
        return state.optimizer.step(state.params, mean)

    def _judge(self, f: Flight, got: ClientUpdate | ClientFailure, r: int) -> tuple[str | None, str | None]:
        """Why an arrival at server step ``r`` is not buffered, and the cause (None, None: it is)."""
        if got is None:
            return f"off line at {f.finish_s:.1f} s, before it would have finished (fl.stragglers.trace)", S.CAUSE_OFFLINE
        if isinstance(got, ClientFailure):
            return got.reason, got.cause.value
        if self.cfg.max_staleness is not None and r - f.version > self.cfg.max_staleness:
            return (f"stale: started on version {f.version}, {r - f.version} server steps ago "
                    f"(> fl.async.max_staleness={self.cfg.max_staleness})"), S.CAUSE_STALE
        return None, None

    def step(self, state: ServerState, failures: ClientFailures | None = None) -> AsyncRecord:
        """Take arrivals in simulated order until the buffer holds ``buffer_size`` updates, then step the server
        (``state.round`` + 1); the step's record. ``failures``: the run's tally (each arrival is a client asked)."""
        t0, r, clock0 = time.perf_counter(), state.round, self.clock.clock_s
        started, sent = self._start(state)
        sampled: list[str] = []
        dropped: dict[str, str] = {}
        causes: dict[str, str] = {}
        failed_in_a_row, bytes_up = 0, 0
        while len(self.buffer) < self.cfg.buffer_size:
            now = self.clock.next_finish()
            # every arrival of this simulated instant before a freed slot starts again (clients finishing together
            # start together: a buffer of the cohort's size over equally fast clients is a synchronous round)
            while self.clock.next_finish() == now and len(self.buffer) < self.cfg.buffer_size:
                f = self.clock.pop()
                got = self._result(f)
                sampled.append(f.client)
                why, cause = self._judge(f, got, r)
                if why is None:
                    self.buffer.append(Arrival(f, got, r - f.version))
                    bytes_up += got.nbytes
                else:
                    dropped[f.client], causes[f.client] = why, cause
                failed_in_a_row = failed_in_a_row + 1 if isinstance(got, ClientFailure) else 0
                if failures is not None:
                    failures.add(r, [f.client], {f.client: why} if why else {}, {f.client: cause} if why else {})
            if failed_in_a_row >= 2 * max(len(self.population), self.cfg.concurrency):
                raise AllClientsFailed(f"server step {r}: the last {failed_in_a_row} clients to arrive all failed: {dropped}",
                                       all(c == S.CAUSE_ERROR for c in causes.values()))
            if len(self.buffer) < self.cfg.buffer_size:
                more, more_sent = self._start(state)
                started, sent = started + more, sent + more_sent
        if failures is not None:
            failures.check(r)
        arrivals, self.buffer = self.buffer, []
        updates = [a.update for a in arrivals]
        new_params = self._apply(state, arrivals)
        apply_server_hooks(state, self.algorithm, r, new_params, updates, self.population,
                           {a.update.client_id: self.versions[a.flight.version] for a in arrivals})
        state.round = r + 1
        state.sim_clock_s = self.clock.clock_s
        for a in arrivals:
            self.staleness_counts[a.staleness] = self.staleness_counts.get(a.staleness, 0) + 1
        more, more_sent = self._start(state)  # the freed slots start on the new version
        started, sent = started + more, sent + more_sent
        live = {f.version for f in self.clock.flights.values()}
        self.versions = {v: p for v, p in self.versions.items() if v in live}
        parts = sorted({k for u in updates for k in u.loss_parts})
        mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
        return AsyncRecord(
            round=r, sampled=sampled, arrived=[u.client_id for u in updates], dropped=dropped, causes=causes,
            staleness=[a.staleness for a in arrivals], loss=mean([u.loss for u in updates]),
            loss_parts={k: mean([u.loss_parts[k] for u in updates if k in u.loss_parts]) for k in parts},
            bytes_down=sent, bytes_up=bytes_up, duration_s=time.perf_counter() - t0,
            sim_duration_s=self.clock.clock_s - clock0, sim_clock_s=self.clock.clock_s, started=started,
            in_flight=len(self.clock.flights))

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything to continue exactly: the clock, the buffer, the versions in flight and, taken from the
        executor now, the result of every fit in flight (held until its simulated finish comes up)."""
        for key, f in self.clock.flights.items():
            if key not in self.held and not f.offline:
                self.held[key] = self.executor.fit_result(key)
        return {"clock": self.clock.state_dict(), "held": dict(self.held), "versions": dict(self.versions),
                "buffer": [{"flight": asdict(a.flight), "update": a.update, "staleness": a.staleness} for a in self.buffer],
                "staleness_counts": dict(self.staleness_counts)}

    def load_state(self, st: dict[str, Any]) -> None:
        self.clock.load_state(st["clock"])
        self.held, self.versions = dict(st["held"]), dict(st["versions"])
        self.buffer = [Arrival(Flight(**b["flight"]), b["update"], b["staleness"]) for b in st["buffer"]]
        self.staleness_counts = {int(k): v for k, v in st["staleness_counts"].items()}

    def staleness_table(self) -> str:
        """The run's staleness histogram (applied updates per staleness) as CSV."""
        rows = [{"staleness": s, "updates": n} for s, n in sorted(self.staleness_counts.items())]
        return S.write_table(("staleness", "updates"), rows)


def check_async(mode: str, algorithm_name: str, algorithm: Algorithm) -> None:
    """``fl.mode: async`` applies each update on its own: only an algorithm whose aggregate is the sample-weighted
    mean of uploaded weights qualifies (FedAvg, FedAvgM, FedProx, FedAdam/FedAdagrad/FedYogi and their +FT, Ditto,
    FedPer, FedRep, pFedMe variants); Local, Central, SCAFFOLD, FedNova, FedDyn and pFedGraph are refused."""
    if mode == "async" and not algorithm.averages_uploads:
        raise ConfigError("fl.mode", f"'async' applies each client's update on its own as it arrives; fl.algorithm "
                          f"'{algorithm_name}' needs a synchronous round (its aggregate is not the sample-weighted mean "
                          "of uploaded weights): use fl.mode 'sync', or FedAvg, FedAvgM, FedProx, FedAdam or a "
                          "personalisation of them")
