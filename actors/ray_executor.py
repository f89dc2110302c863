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

from fedrsu.fl.execution import check_client_call
from fedrsu.config import ExperimentConfig
from fedrsu.fl.wire import ClientFailure, ClientUpdate, Distribution, EvalResult, FailureCause
from fedrsu.fl.plan import ClientPlan, ClientSpec

from actors.client_actor import ClientHostActor, ClientStartFailed, NotRestored, device_line, host_label
from actors.hosting import assign_hosts, preloads
from actors.placement import Placement
from actors.resources import fit_window

log = logging.getLogger("fedrsu.clients")

RESTART_WAIT_S = 180.0  # how long a call waits for a dead client's actor to come back
RESTART_POLL_S = 0.5


class ClientStartError(RuntimeError):
    """Client actors could not start; ``failures``: each one's :class:`ClientFailure`. ``deterministic``:
    every one raised in its own constructor (its data or model failed to load), so a retry would too."""

    def __init__(self, message: str, failures: dict[str, ClientFailure] | None = None):
        super().__init__(message)  # args == (message,): pickles (and crosses Ray) with its attributes
        self.failures = dict(failures or {})
        self.deterministic = bool(self.failures) and all(f.deterministic for f in self.failures.values())


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def start_hosts(actor_class: Any, host_specs: list[tuple[ClientSpec, ...]], cfg: ExperimentConfig, client_cpus: float,
                torch_threads: int, placement: Placement | None, *, client_gpus: float = 0.0, client_memory: int = 0,
                preload: bool = True) -> list[ray.actor.ActorHandle]:
    """One ``actor_class`` actor per group of ``host_specs`` (client bundle ``h`` of ``placement`` for group ``h``),
    asking for ``client_cpus``, ``client_gpus`` and ``client_memory``; restarted up to ``runtime.max_restarts``."""
    hosts = []
    for h, group in enumerate(host_specs):
        opts: dict[str, Any] = {"num_cpus": client_cpus, "max_restarts": cfg.runtime.max_restarts, "max_task_retries": 0}
        if client_gpus > 0:
            opts["num_gpus"] = client_gpus
        if client_memory > 0:
            opts["memory"] = client_memory
        if placement is not None:
            opts["scheduling_strategy"] = placement.strategy(placement.client_bundles[h])
        hosts.append(actor_class.options(**opts).remote(group, cfg, torch_threads, preload))
    return hosts


def host_groups(plan: ClientPlan, hosts: int | None, preload: bool = True) -> list[tuple[ClientSpec, ...]]:
    """The client specs each of ``hosts`` actors gets (None: one actor per client spec): its clients,
    :func:`~actors.hosting.assign_hosts`; or, when the actors build their clients on first use (not
    ``preload``), every spec: a client then lives on the actor it is first sent to."""
    n = hosts or len(plan.specs)
    if not preload:
        return [tuple(plan.specs)] * min(n, len(plan.specs))
    return [group for group in assign_hosts(list(plan.specs), n) if group]


class RayExecutor:
    """The client actors of ``plan``, started here and killed by :meth:`close`: ``hosts`` actors
    (:class:`~actors.client_actor.ClientHostActor`, one per client spec unless
    ``runtime.clients_per_actor`` packs several, :mod:`actors.hosting`), each in its bundle of
    ``placement``. :meth:`_start_actors` and :meth:`_on_host_restarted` are the seams where a variant
    obtains its actors or prepares a restarted one otherwise (the actor-reusing executor of the tests
    and benches, ``bench/tools/actor_reuse.py``)."""

    actor_class = ClientHostActor  # the Ray actor class of the clients

    def __init__(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                 placement: Placement | None = None, *, client_gpus: float = 0.0, client_memory: int = 0,
                 hosts: int | None = None, started: list[ray.actor.ActorHandle] | None = None):
        self.timeout_s = cfg.runtime.round_timeout_s
        self._started = started
        self.client_gpus, self.client_memory = client_gpus, client_memory
        n_hosts = min(hosts or len(plan.specs), len(plan.specs))
        self.preload = preloads(cfg, len(plan.specs), n_hosts)
        self.host_specs = host_groups(plan, n_hosts, self.preload)
        self._all_ids = [s.client_id for s in plan.specs]
        # which actor holds each client: fixed round-robin when the actors build their clients at start;
        # else given on first use (:meth:`_assign`), to the actor with the least of that call's work
        self.host_of: dict[str, int] = ({s.client_id: h for h, group in enumerate(self.host_specs) for s in group}
                                        if self.preload else {})
        self.host_clients: list[set[str]] = [set() for _ in self.host_specs]
        for cid, h in self.host_of.items():
            self.host_clients[h].add(cid)
        self._pinned: set[str] = set(self.host_of)  # clients whose state lives on their actor (see _assign)
        # clients training at once (actors.resources.fit_window): as many as the CPUs reserved for
        # the client actors (2 on a 2-core laptop, all when each has its own CPU), or with GPU shares
        # the GPU slots they hold (client_gpus 0.25 on 1 GPU: 4 at once); one per actor at a time
        self.window = cfg.runtime.max_concurrent_fits or fit_window(len(self.host_specs), client_cpus, client_gpus,
                                                                      cfg.runtime.client_gpus is None)
        self._fit_s: dict[str, float] = {}  # each client's last measured training time (dispatch order)
        self._pending: dict[int, tuple[str, ray.ObjectRef, float]] = {}  # fl.mode async: key -> (client, its fit, submitted)
        self.puts = 0  # ray.put calls of weights, for the one-put-per-round guarantee
        self.restores: list[str] = []  # clients handed their checkpointed state after a restart, in order
        self._last: tuple[Any, ray.ObjectRef] | None = None
        self._restore_point: dict[str, Any] = {}
        self._recovering: set[str] = set()  # clients whose actor died or restarted and that still need their state
        self._restarted_hosts: set[int] = set()  # hosts that came back and were not prepared yet
        self.info: dict[str, dict[str, Any]] = {}  # per client with an actor: where it runs
        self.host_info: dict[int, dict[str, Any]] = {}  # per actor
        self.hosts: list[ray.actor.ActorHandle] = self._start_actors(plan, cfg, client_cpus, torch_threads, placement)
        self.actors: dict[str, ray.actor.ActorHandle] = {cid: self.hosts[h] for cid, h in self.host_of.items()}
        self._rep = {f"<actor {h}>": h for h in range(len(self.hosts))}  # keys of calls to an actor itself
        self.refresh_info()
        if self._start_errors:
            self.close()
            reasons = {c: f.reason for c, f in self._start_errors.items()}
            raise ClientStartError(f"client actors failed to start: {reasons}", self._start_errors)
        for h, group in enumerate(self.host_specs):  # once per run: which device each actor took
            label = host_label(group) if self.preload else f"actor {h} (its clients as they are first used)"
            log.info(device_line(label, self.host_info[h]))

    def _start_actors(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                      placement: Placement | None) -> list[ray.actor.ActorHandle]:
        """The actors of :attr:`host_specs`: those handed in as ``started`` (started by the caller while this
        process was starting), else a new :attr:`actor_class` actor per host in its bundle of ``placement``."""
        if self._started is not None:
            if len(self._started) != len(self.host_specs):
                raise ValueError(f"{len(self._started)} client actors handed in for {len(self.host_specs)} hosts")
            return list(self._started)
        return start_hosts(self.actor_class, self.host_specs, cfg, client_cpus, torch_threads, placement,
                           client_gpus=self.client_gpus, client_memory=self.client_memory, preload=self.preload)

    def _on_host_restarted(self, host: int) -> None:
        """Called once after host ``host``'s process came back, before its clients get their states."""

    def _restore(self, host: int, states: dict[str, Any]) -> ray.ObjectRef:
        """Hand restarted actor ``host`` its clients' checkpointed states (``None``: the initial state)."""
        return self.hosts[host].set_states.remote(states)

    def client_ids(self) -> list[str]:
        return list(self._all_ids)

    def _host_index(self, key: str) -> int:
        """The actor of client ``key``, or of an actor's own call (:meth:`_hosts_call`)."""
        return self._rep[key] if key in self._rep else self.host_of[key]

    def _assign(self, client_ids: list[str], pin: bool = False) -> None:
        """Give the clients of one call their actors. A client that has state on its actor (``pinned``:
        it trained, took a protocol step or got a checkpointed state) stays there; the others go where
        this call's clients spread evenly over the actors (fewest first), and ``pin`` fixes them there.
        An unpinned client is at its initial state, so any actor can build it (once a run's clients are
        all pinned, e.g. every client is built at start, nothing moves)."""
        free = [c for c in client_ids if c not in self._pinned and c not in self._rep]
        if not free:
            return
        load = [0] * len(self.hosts)
        for c in client_ids:
            if c in self._pinned:
                load[self.host_of[c]] += 1
        for c in free:
            h = min(range(len(load)), key=lambda i: (load[i], i))
            load[h] += 1
            old = self.host_of.get(c)
            if old != h:
                if old is not None:
                    self.host_clients[old].discard(c)
                self.host_of[c] = h
                self.host_clients[h].add(c)
                self.actors[c] = self.hosts[h]
            if pin:
                self._pinned.add(c)

    def _hosts_call(self, submit: Callable[[int, ray.actor.ActorHandle], ray.ObjectRef]) -> dict[int, Any]:
        """One call per host (``submit(index, actor)``); results by host index, failures as the
        :class:`ClientFailure` of its first client."""
        self._recover(list(self._recovering))
        got = self._call(list(self._rep), lambda c: submit(self._rep[c], self.hosts[self._rep[c]]), recover=False)
        return {self._rep[c]: v for c, v in got.items()}

    def refresh_info(self) -> dict[str, dict[str, Any]]:
        """Ask every actor where it runs (node, pid, restarted, GPU ids, device); dead ones keep their last answer."""
        self._start_errors: dict[str, ClientFailure] = {}
        for h, v in self._hosts_call(lambda h, a: a.ready.remote()).items():
            if isinstance(v, ClientFailure):
                self._start_errors.update({c: v for c in self.host_clients[h]} or {f"actor {h}": v})
                continue
            self.host_info[h] = {k: x for k, x in v.items() if k != "clients"}
            for cid in self.host_clients[h]:
                self.info[cid] = {**self.host_info[h], "client_id": cid, "host": h, "hosted": len(self.host_clients[h]),
                                  **v["clients"].get(cid, {})}
        return self.info

    # ------------------------------------------------------------------ faults
    def _host_lost(self, cid: str) -> None:
        """``cid``'s actor died or came back restarted: every client it hosts needs its state again."""
        h = self._host_index(cid)
        self._restarted_hosts.add(h)
        self._recovering.update(self.host_clients[h])

    def _recover(self, client_ids: Iterable[str], wait_s: float = RESTART_WAIT_S) -> None:
        """Wait for the restarted actors among those of ``client_ids`` and restore those clients'
        checkpointed state (one call per actor). An actor that is gone for good (restarts used up)
        stays failed."""
        todo = [c for c in client_ids if c in self._recovering]
        deadline = time.monotonic() + wait_s
        while todo:
            by_host: dict[int, list[str]] = {}
            for c in todo:
                by_host.setdefault(self.host_of[c], []).append(c)
            for h in sorted(set(by_host) & self._restarted_hosts):
                self._on_host_restarted(h)
            refs = {h: self._restore(h, {c: self._restore_point.get(c) for c in cs}) for h, cs in by_host.items()}
            ray.wait(list(refs.values()), num_returns=len(refs), timeout=max(0.0, deadline - time.monotonic()))
            again = []
            for h, ref in refs.items():
                try:
                    ray.get(ref, timeout=0)
                    self.restores.extend(by_host[h])
                    self._recovering.difference_update(by_host[h])
                    self._restarted_hosts.discard(h)
                except ActorDiedError:
                    self._recovering.difference_update(by_host[h])  # permanently dead: every later call fails at once
                except (RayActorError, GetTimeoutError):
                    again.extend(by_host[h])  # still restarting
            if not again or time.monotonic() >= deadline:
                return
            time.sleep(RESTART_POLL_S)
            todo = again

    def _failure(self, cid: str, exc: BaseException, late: bool = False) -> ClientFailure:
        """The :class:`ClientFailure` of ``cid``'s call that raised ``exc`` (or, ``late``, missed the deadline):
        the one place where a failure's cause is decided."""
        if late:
            return ClientFailure(cid, f"late: no update within the {self.timeout_s:g} s round deadline (cancelled)",
                                 FailureCause.LATE)
        if isinstance(exc, RayTaskError) and isinstance(exc.cause, ClientStartFailed):  # its clients could not load
            return ClientFailure(cid, f"actor failed to start: {str(exc.cause)[:2000]}", FailureCause.ERROR)
        if isinstance(exc, RayActorError) and exc.actor_init_failed:  # its process failed while starting
            return ClientFailure(cid, f"actor failed to start: {_first_line(exc)}", FailureCause.FAULT)
        if isinstance(exc, RayActorError):
            self._host_lost(cid)
            return ClientFailure(cid, f"actor died: {_first_line(exc)}", FailureCause.FAULT)
        if isinstance(exc, RayTaskError) and isinstance(exc.cause, NotRestored):
            self._host_lost(cid)
            return ClientFailure(cid, f"actor restarted: {_first_line(exc.cause)}", FailureCause.FAULT)
        if isinstance(exc, TaskCancelledError):
            return ClientFailure(cid, "cancelled", FailureCause.FAULT)
        cause = exc.cause if isinstance(exc, RayTaskError) and exc.cause is not None else exc
        return ClientFailure(cid, f"{type(cause).__name__}: {_first_line(cause)}", FailureCause.ERROR)

    def _call(self, client_ids: Iterable[str], submit: Callable[[str], ray.ObjectRef],
              timeout_s: float | None = None, window: int | None = None, recover: bool = True,
              pin: bool = False) -> dict[str, Any]:
        """Recover restarted actors, submit one call per client, gather the results by client;
        failures as :class:`ClientFailure`; ``pin``: the call changes the clients' state (:meth:`_assign`).
        With a ``window`` (fits), at most that many calls are in
        flight and at most one per actor, the next one as soon as one finishes; without, all go at
        once (an actor runs its queue in order). Work not done after ``timeout_s`` is cancelled and
        reported late."""
        queue = list(client_ids)
        if not queue:
            return {}
        self._assign(queue, pin)
        if recover:
            self._recover(queue)
        end = None if timeout_s is None else time.monotonic() + timeout_s
        limit = window or len(queue)
        refs: dict[str, ray.ObjectRef] = {}
        busy: dict[ray.ObjectRef, int] = {}  # in flight -> its host (windowed calls: one per host)
        inflight: list[ray.ObjectRef] = []
        while queue or inflight:
            while queue and len(inflight) < limit:
                taken = set(busy.values())
                cid = next((c for c in queue if self._host_index(c) not in taken), None) if window else queue[0]
                if cid is None:
                    break
                queue.remove(cid)
                refs[cid] = submit(cid)
                inflight.append(refs[cid])
                busy[refs[cid]] = self._host_index(cid)
            remaining = None if end is None else max(0.0, end - time.monotonic())
            ready, inflight = ray.wait(inflight, num_returns=1 if queue else len(inflight), timeout=remaining)
            for ref in ready:
                busy.pop(ref, None)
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
        got = self._call(client_ids, lambda c: self.actors[c].planned_steps.remote(c))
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
            return self.actors[cid].fit.remote(cid, round_idx, weights, extras, max_steps.get(cid))

        # as many actors as training slots or fewer: each actor gets its whole queue at once and runs it
        # back to back; more actors than slots: at most a window's worth at once, one per actor
        window = self.window if len(self.hosts) > self.window else None
        got = self._call(self._longest_first(client_ids), submit, self.timeout_s, window, pin=True)
        for cid, r in got.items():
            if isinstance(r, ClientUpdate):
                self._fit_s[cid] = r.train_time_s
        return {cid: got[cid] for cid in client_ids if isinstance(got.get(cid), (ClientUpdate, ClientFailure))}

    def submit_fit(self, key: int, client_id: str, round_idx: int, distribution: Distribution,
                   max_steps: int | None) -> None:
        """Start one client's fit on its actor (``fl.mode: async``): it runs as soon as the actor is free (an actor
        runs its calls in order), while this process goes on; one ``ray.put`` per version of the weights."""
        self._assign([client_id], pin=True)
        self._recover([client_id])
        weights = self._weights_ref(distribution.params_for(client_id))
        extras = ray.put(dict(distribution.extras)) if distribution.extras else {}
        ref = self.actors[client_id].fit.remote(client_id, round_idx, weights, extras, max_steps)
        self._pending[key] = (client_id, ref, time.monotonic())

    def fit_result(self, key: int) -> ClientUpdate | ClientFailure:
        """Fit ``key``'s update, waiting for it; ``runtime.round_timeout_s`` counts from its submission (a fit
        not back by then is cancelled and reported late), a failure is the client's :class:`ClientFailure`."""
        cid, ref, submitted = self._pending.pop(key)
        timeout = None if self.timeout_s is None else max(0.0, submitted + self.timeout_s - time.monotonic())
        ready, _ = ray.wait([ref], timeout=timeout)
        if not ready:
            ray.cancel(ref)
            return self._failure(cid, GetTimeoutError(), late=True)
        try:
            got = ray.get(ref)
        except RayError as exc:  # actor death, task errors, cancellation, unpicklable errors
            return self._failure(cid, exc)
        self._fit_s[cid] = got.train_time_s
        return got

    @property
    def fit_seconds(self) -> dict[str, float]:
        """Each client's last measured local training time (``ClientUpdate.train_time_s``)."""
        return dict(self._fit_s)

    def _longest_first(self, client_ids: list[str]) -> list[str]:
        """Dispatch order of a round's fits: longest last-measured training first (clients not
        measured yet lead), so the window's last slots get short jobs and the cores finish
        together (longest-processing-time-first list scheduling). Results keep the round's order."""
        return sorted(client_ids, key=lambda c: -self._fit_s.get(c, math.inf))

    def evaluate(self, client_ids, params, personal, split="test"):
        ref = self._weights_ref(params)
        got = self._call(client_ids, lambda c: self.actors[c].evaluate.remote(c, ref, personal, split))
        return {cid: r for cid, r in got.items() if isinstance(r, (EvalResult, ClientFailure))}

    def personal_params(self, client_ids):
        got = self._call(client_ids, lambda c: self.actors[c].personal_params.remote(c))
        return {cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)}

    def client_call(self, client_ids, method, args=None, timeout_s=None):
        check_client_call(method)
        args = args or {}
        got = self._call(client_ids, lambda c: self.actors[c].client_call.remote(c, method, tuple(args.get(c, ()))), timeout_s,
                         pin=True)
        return {cid: got[cid] for cid in client_ids if cid in got}

    def get_client_states(self):
        """Every client's state; this becomes the restore point of restarted actors. A client
        whose actor cannot answer keeps its previous restore point (it lost what came after)."""
        for h, got in self._hosts_call(lambda h, a: a.get_states.remote()).items():
            if not isinstance(got, ClientFailure):  # an actor that built a client before it moved keeps a stale copy
                self._restore_point.update({c: st for c, st in got.items() if self.host_of.get(c) == h})
        return {cid: self._restore_point.get(cid) for cid in self._all_ids}

    def set_client_states(self, states) -> None:
        self._restore_point.update(states)
        self._recovering -= set(states)  # the states being set are the restore
        by_host: dict[int, dict[str, Any]] = {}
        self._assign([c for c, st in states.items() if st is not None], pin=True)  # one never used keeps no actor
        states = {c: st for c, st in states.items() if c in self.host_of}
        for cid, st in states.items():
            by_host.setdefault(self.host_of[cid], {})[cid] = st
        got = self._hosts_call(lambda h, a: a.set_states.remote(by_host.get(h, {})))
        failed = {f"actor {h}": f.reason for h, f in got.items() if isinstance(f, ClientFailure)}
        if failed:
            raise RuntimeError(f"could not restore client states: {failed}")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until every actor has finished its queued work (e.g. cancelled tasks winding down)."""
        refs = [a.ready.remote() for a in self.hosts]
        ray.wait(refs, num_returns=len(refs), timeout=timeout_s)

    def close(self) -> None:
        """Kill the client actors (and cancel the fits still in flight)."""
        for _, ref, _ in self._pending.values():
            ray.cancel(ref)
        self._pending.clear()
        for a in self.hosts:
            ray.kill(a, no_restart=True)
        self.hosts.clear()
        self.actors.clear()

