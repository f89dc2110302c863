"""The RSU client actor: one per client, holding its shard, model and personal state for the whole run.

Fault handling lives here and in :mod:`actors.ray_executor`:

- a ``fit`` that raises or is cancelled rolls the client's state back to where the round
  started, so a failed client costs the round its update only;
- a restarted actor (Ray re-runs ``__init__`` after the process died) refuses work until the
  executor has handed it the client state of the last checkpoint (:class:`NotRestored`);
- ``runtime.inject`` makes faults real for drills: a per-mini-batch delay (a slow RSU, which
  a round deadline cancels cooperatively) and a process crash in given rounds.
"""
from __future__ import annotations

import os
import signal
import time
import warnings
from typing import Any, Callable

import ray
import torch

from fedrsu.rsu.client import RSUClient
from fedrsu.config import ExperimentConfig
from fedrsu.device import describe
from fedrsu.execution import check_client_call
from fedrsu.rng_state import rng_state, set_rng_state
from fedrsu.tuning.o3d import load_open3d
from fedrsu.tuning.memory import release_memory_soon, reuse_freed_memory
from fedrsu.plan import ClientSpec

CANCEL_POLL_S = 0.05


class NotRestored(RuntimeError):
    """The actor was restarted after a failure and has not received its checkpointed state yet."""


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


def device_line(client_id: str, info: dict[str, Any]) -> str:
    """What a client's ``ready()`` says about its device, as one log line, e.g.
    ``client ips300/PC1: device cpu (auto; no GPU assigned)`` or
    ``client ips300/PC1: device cpu (auto; GPU ids [0] assigned, CUDA_VISIBLE_DEVICES=0, but CUDA is not available)``."""
    device, requested, ids = info.get("device"), info.get("requested_device", "?"), info.get("gpu_ids") or []
    if not ids:
        why = "no GPU assigned"
    else:
        why = (f"GPU ids {list(ids)} ({info.get('gpu_share', 0):g} GPU) assigned, "
               f"CUDA_VISIBLE_DEVICES={info.get('cuda_visible_devices')}")
        if device is not None and not str(device).startswith("cuda"):
            why += ", but CUDA is not available"
    return f"client {client_id}: device {device} ({requested}; {why})"


class RSUClientProcess:
    """What a client's actor process runs; :data:`RSUClientActor` is this class as a Ray actor.
    It stays a plain class because Ray forbids subclassing actor classes."""

    def __init__(self, spec: ClientSpec, cfg: ExperimentConfig, torch_threads: int):
        reuse_freed_memory()  # training reuses its freed heap; release_memory_soon() trims after each call
        self._configure(spec, cfg, torch_threads)
        with warnings.catch_warnings():  # Ray 2.60 reads its own deprecated actor_id property here
            warnings.simplefilter("ignore", DeprecationWarning)
            self.restarts = int(ray.get_runtime_context().was_current_actor_reconstructed)
        self.restored = not self.restarts  # a fresh actor's state is the run's initial state

    def _configure(self, spec: ClientSpec, cfg: ExperimentConfig, torch_threads: int) -> None:
        torch.set_num_threads(torch_threads)
        self.requested_device = cfg.runtime.device
        self.client = RSUClient(spec, cfg)  # on fedrsu.device.resolve_device(runtime.device): raises if it cannot
        if self.client.device.type == "cpu":
            load_open3d()  # the CPU neighbour searches need it: load it now, not inside the first round's deadline
        cid = spec.client_id
        self.delay_s = cfg.runtime.inject.delay_s.get(cid, 0.0)
        self.crash_rounds = set(cfg.runtime.inject.crash.get(cid, ()))

    def _require_restored(self) -> None:
        if not self.restored:
            raise NotRestored(f"client '{self.client.spec.client_id}' was restarted and waits for its checkpointed state")

    def ready(self) -> dict[str, Any]:
        """Where this client runs: node, process, threads, and its GPU: the ids and share Ray
        assigned, ``CUDA_VISIBLE_DEVICES``, and the device it trains on (``auto`` falling back to
        the CPU shows here)."""
        ctx = ray.get_runtime_context()
        return {"client_id": self.client.spec.client_id, "num_train": self.client.num_train,
                "num_test": len(self.client.test_pairs), "node_id": ctx.get_node_id(), "pid": os.getpid(),
                "restarted": bool(self.restarts), "torch_threads": torch.get_num_threads(),
                "gpu_ids": list(ray.get_gpu_ids()), "gpu_share": float(ctx.get_assigned_resources().get("GPU", 0.0)),
                "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
                "requested_device": self.requested_device,
                "device": device_name(getattr(self.client, "device", None))}

    def planned_steps(self) -> int:
        return self.client.planned_steps()

    def fit(self, round_idx: int, params, extras, max_steps: int | None):
        """One round of local work. ``params`` arrives resolved from the round's single
        ObjectRef (a read-only view); on any failure the round-start state comes back."""
        self._require_restored()
        before = self.client.get_state()
        gate = batch_gate(self.delay_s, round_idx in self.crash_rounds)
        try:
            return self.client.fit(round_idx, params, extras, max_steps, should_stop=gate)
        except BaseException:
            self.client.set_state(before)
            raise
        finally:
            release_memory_soon()

    def evaluate(self, params, personal: bool):
        self._require_restored()
        try:
            return self.client.evaluate(params, personal)
        finally:
            release_memory_soon()

    def personal_params(self):
        self._require_restored()
        return self.client.personal_params()

    def client_call(self, method: str, args: tuple):
        """An extension's client step (``fedrsu.execution.CLIENT_CALLS``), e.g. secure aggregation."""
        self._require_restored()
        check_client_call(method)
        return getattr(self.client, method)(*args)

    def get_state(self):
        self._require_restored()
        return {**self.client.get_state(), "rng": rng_state()}

    def set_state(self, state) -> None:
        """Load a checkpointed client state (``None``: keep the initial state) and accept work again."""
        if state is not None:
            self.client.set_state(state)
            if "rng" in state:
                set_rng_state(state["rng"])
        self.restored = True


RSUClientActor = ray.remote(RSUClientProcess)
