"""ClientExecutor over Ray actors: one ``ray.put`` of the round's weights, ``ray.wait``.

Failed or dead actors become failed clients for that round; the round goes on.
"""
from __future__ import annotations

from typing import Any, Mapping

import ray

from fedrsu.algorithm import Distribution
from fedrsu.config import ExperimentConfig
from fedrsu.execution import ClientFailure, ClientUpdate, EvalResult
from fedrsu.plan import ClientPlan

from actors.client_actor import RSUClientActor
from actors.placement import Placement


class RayExecutor:
    def __init__(self, plan: ClientPlan, cfg: ExperimentConfig, client_cpus: float, torch_threads: int,
                 placement: Placement | None = None):
        cfg_dict = cfg.to_dict()
        self.actors = {}
        for i, spec in enumerate(plan.specs):
            opts: dict[str, Any] = {"num_cpus": client_cpus}
            if placement is not None:
                opts["scheduling_strategy"] = placement.strategy(placement.client_bundles[i])
            self.actors[spec.client_id] = RSUClientActor.options(**opts).remote(spec, cfg_dict, torch_threads)
        self.info = {i["client_id"]: i for i in ray.get([a.ready.remote() for a in self.actors.values()])}
        self.puts = 0  # ray.put calls of weights, for the one-put-per-round guarantee
        self._last: tuple[Any, ray.ObjectRef] | None = None

    def client_ids(self) -> list[str]:
        return list(self.actors)

    def planned_steps(self, client_ids: list[str]) -> dict[str, int]:
        return dict(zip(client_ids, ray.get([self.actors[cid].planned_steps.remote() for cid in client_ids])))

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

    def _gather(self, refs: Mapping[str, ray.ObjectRef]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        ray.wait(list(refs.values()), num_returns=len(refs))
        for cid, ref in refs.items():
            try:
                out[cid] = ray.get(ref)
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError, ray.exceptions.TaskCancelledError) as exc:
                out[cid] = ClientFailure(cid, f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
        return out

    def fit(self, round_idx: int, client_ids: list[str], distribution: Distribution, max_steps: Mapping[str, int | None]):
        shared = self._weights_ref(distribution.shared)
        extras = ray.put(dict(distribution.extras)) if distribution.extras else {}
        refs = {}
        for cid in client_ids:
            weights = self._weights_ref(distribution.per_client[cid]) if cid in distribution.per_client else shared
            refs[cid] = self.actors[cid].fit.remote(round_idx, weights, extras, max_steps.get(cid))
        return {cid: r for cid, r in self._gather(refs).items() if isinstance(r, (ClientUpdate, ClientFailure))}

    def evaluate(self, client_ids, params, personal):
        ref = self._weights_ref(params)
        refs = {cid: self.actors[cid].evaluate.remote(ref, personal) for cid in client_ids}
        return {cid: r for cid, r in self._gather(refs).items() if isinstance(r, (EvalResult, ClientFailure))}

    def personal_params(self, client_ids):
        got = self._gather({cid: self.actors[cid].personal_params.remote() for cid in client_ids})
        return {cid: v for cid, v in got.items() if not isinstance(v, ClientFailure)}

    def get_client_states(self):
        return dict(zip(self.actors, ray.get([a.get_state.remote() for a in self.actors.values()])))

    def set_client_states(self, states) -> None:
        ray.get([self.actors[cid].set_state.remote(st) for cid, st in states.items()])

    def close(self) -> None:
        for a in self.actors.values():
            ray.kill(a)
        self.actors.clear()
