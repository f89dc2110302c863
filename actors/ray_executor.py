"""ClientExecutor over Ray actors: one ``ray.put`` of the round's weights, ``ray.wait`` with a deadline.

What can go wrong in a round, and what it costs (only that client's update, never the round):

- the client's work raises: a failed client (its actor rolled its state back);
- it misses ``runtime.round_timeout_s``: the task is cancelled (``ray.cancel``; the client's
  local loop sees ``is_canceled()`` before its next mini-batch) and the client is dropped as late;
- its actor process dies: a failed client; Ray restarts the actor (``runtime.max_restarts``) and
  this executor hands it the client state of the last checkpoint before it works again.

The last checkpoint's client states are the ones :meth:`get_client_states` returned (the
experiment checkpoints through it) or :meth:`set_client_states` loaded.
"""
from __future__ import annotations

from typing import Any, Mapping

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError, TaskCancelledError

from fedrsu.algorithm import Distribution
from fedrsu.config import ExperimentConfig
from fedrsu.execution import ClientFailure, ClientUpdate, EvalResult
from fedrsu.plan import ClientPlan

from actors.client_actor import NotRestored, RSUClientActor
from actors.placement import Placement


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


class RayExecutor:
    def __init__(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                 placement: Placement | None = None):
        cfg_dict = cfg.to_dict()
        self.timeout_s = cfg.runtime.round_timeout_s
        self.actors: dict[str, ray.actor.ActorHandle] = {}
        for i, spec in enumerate(plan.specs):
            opts: dict[str, Any] = {"num_cpus": client_cpus, "max_restarts": cfg.runtime.max_restarts, "max_task_retries": 0}
            if placement is not None:
                opts["scheduling_strategy"] = placement.strategy(placement.client_bundles[i])
            self.actors[spec.client_id] = RSUClientActor.options(**opts).remote(spec, cfg_dict, torch_threads)
        self.info: dict[str, dict[str, Any]] = {}
        self.refresh_info()
        self.puts = 0  # ray.put calls of weights, for the one-put-per-round guarantee
        self.restores: list[str] = []  # clients handed their checkpointed state after a restart, in order
        self._last: tuple[Any, ray.ObjectRef] | None = None
        self._restore_point: dict[str, Any] = {}

    def client_ids(self) -> list[str]:
        return list(self.actors)

    def refresh_info(self) -> dict[str, dict[str, Any]]:
        """Ask every actor where it runs (node, pid, restarted); dead ones keep their last answer."""
        got = self._gather({cid: a.ready.remote() for cid, a in self.actors.items()})
        self.info.update({cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)})
        return self.info

    # ------------------------------------------------------------------ faults
    def _restore(self, cid: str) -> None:
        """Queue the last checkpoint's state on a restarted actor; Ray runs it before later calls."""
        self.actors[cid].set_state.remote(self._restore_point.get(cid))
        self.restores.append(cid)

    def _failure(self, cid: str, exc: BaseException, late: bool = False) -> ClientFailure:
        if late:
            return ClientFailure(cid, f"late: no update within the {self.timeout_s:g} s round deadline (cancelled)")
        if isinstance(exc, RayActorError):
            self._restore(cid)
            return ClientFailure(cid, f"actor died: {_first_line(exc)}")
        if isinstance(exc, RayTaskError) and isinstance(exc.cause, NotRestored):
            self._restore(cid)
            return ClientFailure(cid, f"actor restarted: {_first_line(exc.cause)}")
        if isinstance(exc, TaskCancelledError):
            return ClientFailure(cid, "cancelled")
        cause = exc.cause if isinstance(exc, RayTaskError) and exc.cause is not None else exc
        return ClientFailure(cid, f"{type(cause).__name__}: {_first_line(cause)}")

    def _gather(self, refs: Mapping[str, ray.ObjectRef], timeout_s: float | None = None) -> dict[str, Any]:
        """Results by client; failures as :class:`ClientFailure`. Work still running after
        ``timeout_s`` is cancelled and reported late."""
        if not refs:
            return {}
        _, pending = ray.wait(list(refs.values()), num_returns=len(refs), timeout=timeout_s)
        late = set(pending)
        for ref in late:
            ray.cancel(ref)
        out: dict[str, Any] = {}
        for cid, ref in refs.items():
            if ref in late:
                out[cid] = self._failure(cid, GetTimeoutError(), late=True)
                continue
            try:
                out[cid] = ray.get(ref)
            except (RayActorError, RayTaskError, TaskCancelledError) as exc:
                out[cid] = self._failure(cid, exc)
        return out

    # ------------------------------------------------------------------ executor protocol
    def planned_steps(self, client_ids: list[str]) -> dict[str, int]:
        got = self._gather({cid: self.actors[cid].planned_steps.remote() for cid in client_ids})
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
        refs = {}
        for cid in client_ids:
            weights = self._weights_ref(distribution.per_client[cid]) if cid in distribution.per_client else shared
            refs[cid] = self.actors[cid].fit.remote(round_idx, weights, extras, max_steps.get(cid))
        got = self._gather(refs, self.timeout_s)
        return {cid: r for cid, r in got.items() if isinstance(r, (ClientUpdate, ClientFailure))}

    def evaluate(self, client_ids, params, personal):
        ref = self._weights_ref(params)
        got = self._gather({cid: self.actors[cid].evaluate.remote(ref, personal) for cid in client_ids})
        return {cid: r for cid, r in got.items() if isinstance(r, (EvalResult, ClientFailure))}

    def personal_params(self, client_ids):
        got = self._gather({cid: self.actors[cid].personal_params.remote() for cid in client_ids})
        return {cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)}

    def get_client_states(self):
        """Every client's state; this becomes the restore point of restarted actors. A client
        whose actor cannot answer keeps its previous restore point (it lost what came after)."""
        got = self._gather({cid: a.get_state.remote() for cid, a in self.actors.items()})
        for cid, st in got.items():
            if not isinstance(st, ClientFailure):
                self._restore_point[cid] = st
        return {cid: self._restore_point.get(cid) for cid in self.actors}

    def set_client_states(self, states) -> None:
        refs = {cid: self.actors[cid].set_state.remote(st) for cid, st in states.items()}
        self._restore_point.update(states)
        failed = {cid: f.reason for cid, f in self._gather(refs).items() if isinstance(f, ClientFailure)}
        if failed:
            raise RuntimeError(f"could not restore client states: {failed}")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until every actor has finished its queued work (e.g. cancelled tasks winding down)."""
        refs = [a.planned_steps.remote() for a in self.actors.values()]
        ray.wait(refs, num_returns=len(refs), timeout=timeout_s)

    def close(self) -> None:
        for a in self.actors.values():
            ray.kill(a, no_restart=True)
        self.actors.clear()

