"""The RSU client actor: it hosts one client (the default) or several (``runtime.clients_per_actor``),
holding each hosted client's shard, model and personal state for the whole run. Every call names the
client it is for.

A host of a large run (a population, more than :data:`~actors.hosting.PRELOAD_MAX_CLIENTS` clients)
builds a client when it is first used and keeps at most ``runtime.live_clients_per_actor`` of them live: the least recently used one is parked as its state (``RSUClient.get_state``: the
algorithm state and the weights it last received) and rebuilt from it when used again, which gives the
same results as keeping it (every call seeds its own random streams, :func:`fedrsu.fl.client.phase_rng`, and
loads the weights it trains from first). For the same reason the hosted clients share one backbone
module: what persists of a client is its state, never the module's weights (``tests/test_runtime_algorithms.py``
checks every algorithm against one client per process).

Fault handling lives here and in :mod:`actors.ray_executor`:

- a ``fit`` that raises or is cancelled rolls the client's state back to where the round
  started, so a failed client costs the round its update only;
- a restarted actor (Ray re-runs ``__init__`` after the process died) refuses work for each of its
  clients until the executor has handed that client its state of the last checkpoint (:class:`NotRestored`);
- ``runtime.inject`` makes faults real for drills: a per-mini-batch delay (a slow RSU, which
  a round deadline cancels cooperatively) and a process crash in given rounds.
"""
from __future__ import annotations

import os
import signal
import time
import warnings
from collections import OrderedDict
from typing import Any, Callable

import ray
import torch

from fedrsu.fl.algorithms import build_algorithm
from fedrsu.sceneflow.model import build_model
from fedrsu.rsu.client import RSUClient
from fedrsu.config import ExperimentConfig
from fedrsu.common.device import describe, resolve_device
from fedrsu.fl.execution import check_client_call
from fedrsu.common.rng_state import rng_state, set_rng_state
from fedrsu.common.tuning.o3d import load_open3d
from fedrsu.sceneflow.ops import cpu_searches_need_open3d
from fedrsu.common.tuning.memory import release_memory_soon, reuse_freed_memory
from fedrsu.fl.plan import ClientSpec
from fedrsu.common import params as P


CANCEL_POLL_S = 0.05


class NotRestored(RuntimeError):
    """The actor was restarted after a failure and has not received its checkpointed state yet."""


class ClientStartFailed(RuntimeError):
    """The actor could not build its clients (their data or model, or the device, failed to load): raised by
    every call, with the error in one line. A plain exception, so it crosses Ray as itself even when the error
    behind it would not unpickle in the caller; the executor maps it to an ``error`` cause."""


def cancelled() -> bool:
    """True when Ray cancelled the task this actor is running (``ray.cancel``)."""
    return bool(ray.get_runtime_context().is_canceled())


def batch_gate(delay_s: float, crash: bool) -> Callable[[], bool]:
    """The local loop's ``should_stop``, called before every mini-batch: injects the configured
    delay (sleeping in short slices so a cancel is seen at once), crashes the process when told,
    and reports Ray's cancel flag."""

    def gate() -> bool:
        if crash:
            os.kill(os.getpid(), signal.SIGKILL)
        end = time.monotonic() + delay_s
        while time.monotonic() < end:
            if cancelled():
                return True
            time.sleep(min(CANCEL_POLL_S, max(0.0, end - time.monotonic())))
        return cancelled()

    return gate


def device_name(device: Any) -> str | None:
    """``describe(device)`` for a torch device, else its text (None: the client has no device)."""
    if isinstance(device, torch.device):
        return describe(device)
    return None if device is None else str(device)


def host_label(specs) -> str:
    """The clients an actor hosts, for a log line: ``client ips300/PC1`` or ``clients pop/00001 and 49 more``."""
    ids = [s.client_id for s in specs]
    return f"client {ids[0]}" if len(ids) == 1 else f"clients {ids[0]} and {len(ids) - 1} more"


def device_line(label: str, info: dict[str, Any]) -> str:
    """What an actor's ``ready()`` says about its device, as one log line, e.g.
    ``client ips300/PC1: device cpu (auto; no GPU assigned)`` or
    ``client ips300/PC1: device cpu (auto; GPU ids [0] assigned, CUDA_VISIBLE_DEVICES=0, but CUDA is not available)``;
    ``label``: :func:`host_label` of its clients."""
    device, requested, ids = info.get("device"), info.get("requested_device", "?"), info.get("gpu_ids") or []
    if not ids:
        why = "no GPU assigned"
    else:
        why = (f"GPU ids {list(ids)} ({info.get('gpu_share', 0):g} GPU) assigned, "
               f"CUDA_VISIBLE_DEVICES={info.get('cuda_visible_devices')}")
        if device is not None and not str(device).startswith("cuda"):
            why += ", but CUDA is not available"
    return f"{label}: device {device} ({requested}; {why})"


class ClientHostProcess:
    """What a client actor's process runs; :data:`ClientHostActor` is this class as a Ray actor.
    It stays a plain class because Ray forbids subclassing actor classes.

    ``preload``: build every hosted client now (its data and model; an error fails the actor's
    start); else each client is built when first used and at most ``runtime.live_clients_per_actor``
    stay built."""

    def __init__(self, specs: tuple[ClientSpec, ...], cfg: ExperimentConfig, torch_threads: int, preload: bool = True):
        reuse_freed_memory()  # training reuses its freed heap; release_memory_soon() trims after each call
        self.start_error: str | None = None
        try:
            self._configure(specs, cfg, torch_threads, preload)
        except Exception as exc:  # noqa: BLE001 - raised by every call as ClientStartFailed (see that class)
            self.start_error = f"{type(exc).__name__}: {' '.join(str(exc).split())[:2000]}"
        with warnings.catch_warnings():  # Ray 2.60 reads its own deprecated actor_id property here
            warnings.simplefilter("ignore", DeprecationWarning)
            self.restarts = int(ray.get_runtime_context().was_current_actor_reconstructed)
        # a fresh actor's clients start from the run's initial state; a restarted one's wait for theirs
        self.restored: set[str] = set() if self.restarts else set(self.specs)

    def _configure(self, specs: tuple[ClientSpec, ...], cfg: ExperimentConfig, torch_threads: int,
                   preload: bool = True) -> None:
        torch.set_num_threads(torch_threads)
        self.cfg = cfg
        self.requested_device = cfg.runtime.device
        self.specs = {s.client_id: s for s in specs}
        self.live = max(1, len(specs) if preload else cfg.runtime.live_clients_per_actor)
        self.clients: OrderedDict[str, RSUClient] = OrderedDict()  # built clients, least recently used first
        self.parked: dict[str, Any] = {}  # client -> state of a client built before and parked since
        self.received: dict[str, int] = {}  # client -> bytes of weights and extras its fits received (comm/bytes_down)
        self.sessions: dict[str, Any] = {}  # parked client -> its round session (FLClient.round_session)
        self.algorithm = build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)
        self.model: torch.nn.Module | None = None
        self.device = resolve_device(cfg.runtime.device)  # raises here, at start, if it cannot
        if self.device.type == "cpu" and cpu_searches_need_open3d(cfg.data.num_points):
            load_open3d()  # this run's CPU searches need it: load it now, not inside the first round's deadline
        if preload:
            for cid in self.specs:
                self._client(cid)

    def _client(self, client_id: str) -> RSUClient:
        """The hosted client ``client_id``, built (and unparked) if need be; the least recently
        used one beyond ``live`` is parked."""
        client = self.clients.get(client_id)
        if client is None:
            if client_id not in self.specs:
                raise KeyError(f"client '{client_id}' is not hosted by this actor (it hosts {len(self.specs)} clients)")
            if self.model is None:  # one backbone for the hosted clients: each call loads its own weights into it
                self.model = build_model(self.cfg).to(self.device)
            client = RSUClient(self.specs[client_id], self.cfg, self.algorithm, model=self.model)
            if client_id in self.parked:
                client.set_state(self.parked.pop(client_id))
            if client_id in self.sessions:
                client.resume_session(self.sessions.pop(client_id))
            self.clients[client_id] = client
            while len(self.clients) > self.live:
                old, oldest = self.clients.popitem(last=False)
                self.parked[old] = oldest.get_state()
                if oldest.round_session() is not None:  # mid-protocol (e.g. secure aggregation's keys)
                    self.sessions[old] = oldest.round_session()
        self.clients.move_to_end(client_id)
        return client

    def _started(self) -> None:
        if self.start_error is not None:
            raise ClientStartFailed(self.start_error)

    def _ready_client(self, client_id: str) -> RSUClient:
        self._started()
        if client_id not in self.restored:
            raise NotRestored(f"client '{client_id}' was restarted and waits for its checkpointed state")
        return self._client(client_id)

    def ready(self) -> dict[str, Any]:
        """Where this actor runs: node, process, threads, and its GPU: the ids and share Ray
        assigned, ``CUDA_VISIBLE_DEVICES``, and the device its clients train on (``auto`` falling
        back to the CPU shows here); ``clients``: each built client's training and test pairs; ``specs``: how
        many client specs it holds (all of a population's, which it builds on first use)."""
        self._started()
        ctx = ray.get_runtime_context()
        return {"clients": {cid: {"num_train": c.num_train, "num_test": len(c.test_pairs)} for cid, c in self.clients.items()},
                "specs": len(self.specs), "node_id": ctx.get_node_id(), "pid": os.getpid(),
                "restarted": bool(self.restarts), "torch_threads": torch.get_num_threads(),
                "gpu_ids": list(ray.get_gpu_ids()), "gpu_share": float(ctx.get_assigned_resources().get("GPU", 0.0)),
                "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
                "requested_device": self.requested_device, "device": device_name(self.device)}

    def received_bytes(self) -> dict[str, int]:
        """Bytes of weights and extras each hosted client's fits received (what crossed to this actor)."""
        return dict(self.received)

    def planned_steps(self, client_id: str) -> int:
        return self._ready_client(client_id).planned_steps()

    def fit(self, client_id: str, round_idx: int, params, extras, max_steps: int | None):
        """One round of local work. ``params`` arrives resolved from the round's single
        ObjectRef (a read-only view); on any failure the round-start state comes back."""
        client = self._ready_client(client_id)
        self.received[client_id] = self.received.get(client_id, 0) + P.nbytes(params) + sum(
            P.nbytes(v) for v in (extras or {}).values())
        before = client.get_state()
        inject = self.cfg.runtime.inject
        gate = batch_gate(inject.delay_s.get(client_id, 0.0), round_idx in set(inject.crash.get(client_id, ())))
        try:
            return client.fit(round_idx, params, extras, max_steps, should_stop=gate)
        except BaseException:
            client.set_state(before)
            raise
        finally:
            release_memory_soon()

    def evaluate(self, client_id: str, params, personal: bool, split: str = "test"):
        try:
            return self._ready_client(client_id).evaluate(params, personal, split)
        finally:
            release_memory_soon()

    def personal_params(self, client_id: str):
        return self._ready_client(client_id).personal_params()

    def client_call(self, client_id: str, method: str, args: tuple):
        """An extension's client step (``fedrsu.fl.execution.CLIENT_CALLS``), e.g. secure aggregation."""
        check_client_call(method)
        return getattr(self._ready_client(client_id), method)(*args)

    def get_states(self) -> dict[str, Any]:
        """The state of every hosted client that was built (parked ones included) and is restored;
        the process RNG state rides along (each call reseeds its own streams)."""
        self._started()
        states = {cid: c.get_state() for cid, c in self.clients.items() if cid in self.restored}
        states.update({cid: st for cid, st in self.parked.items() if cid in self.restored})
        rng = rng_state()
        return {cid: {**st, "rng": rng} for cid, st in states.items()}

    def set_state(self, client_id: str, state) -> None:
        """Load a client's checkpointed state (``None``: its initial state) and accept its work again."""
        self._started()
        if client_id not in self.specs:
            raise KeyError(f"client '{client_id}' is not hosted by this actor")
        if state is not None:
            if client_id in self.clients:
                self.clients[client_id].set_state(state)
            else:
                self.parked[client_id] = state  # the client is built from it when first used
            if "rng" in state:
                set_rng_state(state["rng"])
        self.restored.add(client_id)

    def set_states(self, states: dict[str, Any]) -> None:
        """:meth:`set_state` of each client in ``states``."""
        for cid, st in states.items():
            self.set_state(cid, st)


ClientHostActor = ray.remote(ClientHostProcess)
