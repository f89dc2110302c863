"""ClientExecutor over Ray actors: one ``ray.put`` of the round's weights, ``ray.wait`` with a deadline.

What can go wrong in a round, and what it costs (only that client's update, never the round):

- the client's work raises: a failed client (its actor rolled its state back);
- it misses ``runtime.round_timeout_s``: the task is cancelled (``ray.cancel``; the client's
  local loop sees ``is_canceled()`` before its next mini-batch) and the client is dropped as late;
- its actor process dies: a failed client; Ray restarts the actor (``runtime.max_restarts``) and,
  before the client's next call, this executor waits for the restart (at most ``RESTART_WAIT_S``)
  and hands it the client state of the last checkpoint. Calls to an actor that is still
  restarting fail in Ray 2.60 (``ActorUnavailableError``), so the restore is a blocking step.

The last checkpoint's client states are the ones :meth:`get_client_states` returned (the
experiment checkpoints through it) or :meth:`set_client_states` loaded.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable, Iterable, Mapping

import ray
from ray.exceptions import ActorDiedError, GetTimeoutError, RayActorError, RayError, RayTaskError, TaskCancelledError

from fedrsu.execution import check_client_call
from fedrsu.wire import Distribution
from fedrsu.config import ExperimentConfig
from fedrsu.wire import ClientFailure, ClientUpdate, EvalResult
from fedrsu.plan import ClientPlan

from actors.client_actor import NotRestored, RSUClientActor, device_line
from actors.placement import Placement
from actors.resources import fit_window

log = logging.getLogger("fedrsu.clients")

RESTART_WAIT_S = 180.0  # how long a call waits for a dead client's actor to come back
RESTART_POLL_S = 0.5


class ClientStartError(RuntimeError):
    """A client actor could not start (its data or model failed to load)."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


class RayExecutor:
    """One :class:`~actors.client_actor.RSUClientActor` per client spec of ``plan``, started here
    and killed by :meth:`close`. :meth:`_start_actors` and :meth:`_restore` are the seams where a
    variant obtains its actors or restores them otherwise (the actor-reusing executor of the tests
    and benches, ``bench/tools/actor_reuse.py``)."""

    actor_class = RSUClientActor  # the Ray actor class of the clients

    def __init__(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                 placement: Placement | None = None, *, client_gpus: float = 0.0, client_memory: int = 0):
        self.timeout_s = cfg.runtime.round_timeout_s
        self.client_gpus, self.client_memory = client_gpus, client_memory
        # clients training at once (actors.resources.fit_window): as many as the CPUs reserved for
        # them (2 on a 2-core laptop, all when each has its own CPU), or with GPU shares the GPU
        # slots they hold (client_gpus 0.25 on 1 GPU: 4 at once)
        self.window = cfg.runtime.max_concurrent_fits or fit_window(len(plan.specs), client_cpus, client_gpus,
                                                                      cfg.runtime.client_gpus is None)
        self._fit_s: dict[str, float] = {}  # each client's last measured training time (dispatch order)
        self.puts = 0  # ray.put calls of weights, for the one-put-per-round guarantee
        self.restores: list[str] = []  # clients handed their checkpointed state after a restart, in order
        self._last: tuple[Any, ray.ObjectRef] | None = None
        self._restore_point: dict[str, Any] = {}
        self._recovering: set[str] = set()  # actors that died or restarted and still need their state
        self.info: dict[str, dict[str, Any]] = {}
        self.actors: dict[str, ray.actor.ActorHandle] = self._start_actors(plan, cfg, client_cpus, torch_threads,
                                                                           placement)
        self.refresh_info()
        if self._start_errors:
            self.close()
            raise ClientStartError(f"client actors failed to start: {self._start_errors}")
        for cid, info in self.info.items():  # once per run: which device each client took
            log.info(device_line(cid, info))

    def _start_actors(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                      placement: Placement | None) -> dict[str, ray.actor.ActorHandle]:
        """A new :attr:`actor_class` actor per client spec, in its bundle of ``placement``."""
        actors = {}
        for i, spec in enumerate(plan.specs):
            opts: dict[str, Any] = {"num_cpus": client_cpus, "max_restarts": cfg.runtime.max_restarts, "max_task_retries": 0}
            if self.client_gpus > 0:
                opts["num_gpus"] = self.client_gpus
            if self.client_memory > 0:
                opts["memory"] = self.client_memory
            if placement is not None:
                opts["scheduling_strategy"] = placement.strategy(placement.client_bundles[i])
            actors[spec.client_id] = self.actor_class.options(**opts).remote(spec, cfg, torch_threads)
        return actors

    def _restore(self, client_id: str, state: Any) -> ray.ObjectRef:
        """Hand a restarted actor its checkpointed client state (``None``: the initial state)."""
        return self.actors[client_id].set_state.remote(state)

    def client_ids(self) -> list[str]:
        return list(self.actors)

    def refresh_info(self) -> dict[str, dict[str, Any]]:
        """Ask every actor where it runs (node, pid, restarted, GPU ids, device); dead ones keep their last answer."""
        got = self._call(self.actors, lambda c: self.actors[c].ready.remote())
        self.info.update({cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)})
        self._start_errors = {cid: v.reason for cid, v in got.items() if isinstance(v, ClientFailure)}
        return self.info

    # ------------------------------------------------------------------ faults
    def _recover(self, client_ids: Iterable[str], wait_s: float = RESTART_WAIT_S) -> None:
        """Wait for the restarted actors among ``client_ids`` and restore their checkpointed state.
        An actor that is gone for good (restarts used up) stays failed."""
        todo = [c for c in client_ids if c in self._recovering]
        deadline = time.monotonic() + wait_s
        while todo:
            refs = {c: self._restore(c, self._restore_point.get(c)) for c in todo}
            ray.wait(list(refs.values()), num_returns=len(refs), timeout=max(0.0, deadline - time.monotonic()))
            again = []
            for c, ref in refs.items():
                try:
                    ray.get(ref, timeout=0)
                    self.restores.append(c)
                    self._recovering.discard(c)
                except ActorDiedError:
                    self._recovering.discard(c)  # permanently dead: every later call fails at once
                except (RayActorError, GetTimeoutError):
                    again.append(c)  # still restarting
            if not again or time.monotonic() >= deadline:
                return
            time.sleep(RESTART_POLL_S)
            todo = again

    def _failure(self, cid: str, exc: BaseException, late: bool = False) -> ClientFailure:
        if late:
            return ClientFailure(cid, f"late: no update within the {self.timeout_s:g} s round deadline (cancelled)")
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        if "creation task" in str(exc) and lines:  # __init__ raised (its error may not even unpickle here)
            return ClientFailure(cid, f"actor failed to start: {lines[-1][:500]}")
        if isinstance(exc, RayActorError):
            self._recovering.add(cid)
            return ClientFailure(cid, f"actor died: {_first_line(exc)}")
        if isinstance(exc, RayTaskError) and isinstance(exc.cause, NotRestored):
            self._recovering.add(cid)
            return ClientFailure(cid, f"actor restarted: {_first_line(exc.cause)}")
        if isinstance(exc, TaskCancelledError):
            return ClientFailure(cid, "cancelled")
        cause = exc.cause if isinstance(exc, RayTaskError) and exc.cause is not None else exc
        return ClientFailure(cid, f"{type(cause).__name__}: {_first_line(cause)}")

    def _call(self, client_ids: Iterable[str], submit: Callable[[str], ray.ObjectRef],
              timeout_s: float | None = None, window: int | None = None) -> dict[str, Any]:
        """Recover restarted actors, submit one call per client (at most ``window`` in flight,
        the next one as soon as one finishes), gather the results by client; failures as
        :class:`ClientFailure`. Work not done after ``timeout_s`` is cancelled and reported late."""
        queue = list(client_ids)
        if not queue:
            return {}
        self._recover(queue)
        end = None if timeout_s is None else time.monotonic() + timeout_s
        limit = window or len(queue)
        refs: dict[str, ray.ObjectRef] = {}
        inflight: list[ray.ObjectRef] = []
        while queue or inflight:
            while queue and len(inflight) < limit:
                cid = queue.pop(0)
                refs[cid] = submit(cid)
                inflight.append(refs[cid])
            remaining = None if end is None else max(0.0, end - time.monotonic())
            ready, inflight = ray.wait(inflight, num_returns=1 if queue else len(inflight), timeout=remaining)
            if not ready and remaining is not None and time.monotonic() >= end:
                break
        late = set(inflight) | set(queue)
        for ref in inflight:
            ray.cancel(ref)
        out: dict[str, Any] = {}
        for cid in client_ids:
            ref = refs.get(cid)
            if ref is None or ref in late or cid in late:
                out[cid] = self._failure(cid, GetTimeoutError(), late=True)
                continue
            try:
                out[cid] = ray.get(ref)
            except RayError as exc:  # actor death, task errors, cancellation, unpicklable errors
                out[cid] = self._failure(cid, exc)
        return out

    # ------------------------------------------------------------------ executor protocol
    def planned_steps(self, client_ids: list[str]) -> dict[str, int]:
        got = self._call(client_ids, lambda c: self.actors[c].planned_steps.remote())
        return {cid: (0 if isinstance(v, ClientFailure) else int(v)) for cid, v in got.items()}

    def _weights_ref(self, params: Any) -> ray.ObjectRef | None:
        """Put ``params`` once; the same object (e.g. evaluated, then broadcast) reuses its ref."""
        if params is None:
            return None
        if self._last is not None and self._last[0] is params:
            return self._last[1]
        self.puts += 1
        ref = ray.put(params)
        self._last = (params, ref)
        return ref

    def fit(self, round_idx: int, client_ids: list[str], distribution: Distribution, max_steps: Mapping[str, int | None]):
        shared = self._weights_ref(distribution.shared)
        extras = ray.put(dict(distribution.extras)) if distribution.extras else {}

        def submit(cid: str) -> ray.ObjectRef:
            weights = self._weights_ref(distribution.per_client[cid]) if cid in distribution.per_client else shared
            return self.actors[cid].fit.remote(round_idx, weights, extras, max_steps.get(cid))

        got = self._call(self._longest_first(client_ids), submit, self.timeout_s, self.window)
        for cid, r in got.items():
            if isinstance(r, ClientUpdate):
                self._fit_s[cid] = r.train_time_s
        return {cid: got[cid] for cid in client_ids if isinstance(got.get(cid), (ClientUpdate, ClientFailure))}

    def _longest_first(self, client_ids: list[str]) -> list[str]:
        """Dispatch order of a round's fits: longest last-measured training first (clients not
        measured yet lead), so the window's last slots get short jobs and the cores finish
        together (longest-processing-time-first list scheduling). Results keep the round's order."""
        return sorted(client_ids, key=lambda c: -self._fit_s.get(c, math.inf))

    def evaluate(self, client_ids, params, personal):
        ref = self._weights_ref(params)
        got = self._call(client_ids, lambda c: self.actors[c].evaluate.remote(ref, personal))
        return {cid: r for cid, r in got.items() if isinstance(r, (EvalResult, ClientFailure))}

    def personal_params(self, client_ids):
        got = self._call(client_ids, lambda c: self.actors[c].personal_params.remote())
        return {cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)}

    def client_call(self, client_ids, method, args=None, timeout_s=None):
        check_client_call(method)
        args = args or {}
        got = self._call(client_ids, lambda c: self.actors[c].client_call.remote(method, tuple(args.get(c, ()))), timeout_s)
        return {cid: got[cid] for cid in client_ids if cid in got}

    def get_client_states(self):
        """Every client's state; this becomes the restore point of restarted actors. A client
        whose actor cannot answer keeps its previous restore point (it lost what came after)."""
        got = self._call(self.actors, lambda c: self.actors[c].get_state.remote())
        for cid, st in got.items():
            if not isinstance(st, ClientFailure):
                self._restore_point[cid] = st
        return {cid: self._restore_point.get(cid) for cid in self.actors}

    def set_client_states(self, states) -> None:
        self._restore_point.update(states)
        self._recovering -= set(states)  # the states being set are the restore
        got = self._call(states, lambda c: self.actors[c].set_state.remote(states[c]))
        failed = {cid: f.reason for cid, f in got.items() if isinstance(f, ClientFailure)}
        if failed:
            raise RuntimeError(f"could not restore client states: {failed}")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until every actor has finished its queued work (e.g. cancelled tasks winding down)."""
        refs = [a.planned_steps.remote() for a in self.actors.values()]
        ray.wait(refs, num_returns=len(refs), timeout=timeout_s)

    def close(self) -> None:
        """Kill the client actors."""
        for a in self.actors.values():
            ray.kill(a, no_restart=True)
        self.actors.clear()

