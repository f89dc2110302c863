"""How client work is executed: the ClientExecutor protocol and the in-process executor.

The round loop talks only to this protocol, so the same loop runs clients in this process
(tests, debugging) or as Ray actors (``actors.ray_executor.RayExecutor``).
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol

from fedrsu.common import params as P
from fedrsu.fl.wire import ClientFailure, ClientUpdate, Distribution, EvalResult, FailureCause


class ClientExecutor(Protocol):
    def client_ids(self) -> list[str]: ...

    def planned_steps(self, client_ids: list[str]) -> dict[str, int]:
        """Mini-batches of one full round of local work per client (the straggler clock's input)."""
        ...

    def fit(
        self, round_idx: int, client_ids: list[str], distribution: Distribution, max_steps: Mapping[str, int | None]
    ) -> dict[str, ClientUpdate | ClientFailure]: ...

    def evaluate(self, client_ids: list[str], params: P.Params | None, personal: bool,
                 split: str = "test") -> dict[str, EvalResult | ClientFailure]:
        """Each client's metrics on its ``test`` split, or its ``val`` split (data.val_share)."""
        ...

    def submit_fit(self, key: int, client_id: str, round_idx: int, distribution: Distribution,
                   max_steps: int | None) -> None:
        """Start one client's fit (``fl.mode: async``); ``key`` is its handle for :meth:`fit_result`."""
        ...

    def fit_result(self, key: int) -> ClientUpdate | ClientFailure:
        """The result of the fit ``key`` (waiting for it if it is still running)."""
        ...

    def personal_params(self, client_ids: list[str]) -> dict[str, P.Params]: ...

    def client_call(self, client_ids: list[str], method: str, args: Mapping[str, tuple] | None = None,
                    timeout_s: float | None = None) -> dict[str, Any]:
        """``client.<method>(*args[client_id])`` on each client where it lives (a protocol step
        of an extension, e.g. secure aggregation); a client that fails gives a :class:`ClientFailure`.
        Only methods listed in :data:`CLIENT_CALLS` may be called."""
        ...

    def get_client_states(self) -> dict[str, dict[str, Any]]: ...

    def set_client_states(self, states: Mapping[str, dict[str, Any]]) -> None: ...

    def close(self) -> None: ...


CLIENT_CALLS: set[str] = set()  # client methods an executor's ``client_call`` may run (extensions register theirs)


def check_client_call(method: str) -> None:
    if method not in CLIENT_CALLS:
        raise ValueError(f"client method {method!r} is not callable through an executor; registered: {sorted(CLIENT_CALLS)}")


class InProcessExecutor:
    """Runs every client sequentially in this process (deterministic, easy to debug)."""

    def __init__(self, clients: Mapping[str, Any]):
        self._clients = dict(clients)
        self._done: dict[int, ClientUpdate | ClientFailure] = {}  # submitted fits (run at once, in order)

    def client_ids(self) -> list[str]:
        return list(self._clients)

    def planned_steps(self, client_ids):
        return {cid: self._clients[cid].planned_steps() for cid in client_ids}

    def fit(self, round_idx, client_ids, distribution, max_steps):
        out: dict[str, ClientUpdate | ClientFailure] = {}
        for cid in client_ids:
            out[cid] = self._clients[cid].fit(round_idx, distribution.params_for(cid), dict(distribution.extras), max_steps.get(cid))
        return out

    def evaluate(self, client_ids, params, personal, split="test"):
        return {cid: self._clients[cid].evaluate(params, personal, split) for cid in client_ids}

    def submit_fit(self, key, client_id, round_idx, distribution, max_steps):
        """Runs the fit now: a client's state then moves in submission order, as an actor's does."""
        self._done[key] = self._clients[client_id].fit(round_idx, distribution.params_for(client_id),
                                                       dict(distribution.extras), max_steps)

    def fit_result(self, key):
        return self._done.pop(key)

    def personal_params(self, client_ids):
        return {cid: self._clients[cid].personal_params() for cid in client_ids}

    def client_call(self, client_ids, method, args=None, timeout_s=None):
        """Runs the calls in order; an exception of a client becomes its :class:`ClientFailure`
        (the same as the Ray executor reports it)."""
        check_client_call(method)
        out: dict[str, Any] = {}
        for cid in client_ids:
            try:
                out[cid] = getattr(self._clients[cid], method)(*(args or {}).get(cid, ()))
            except Exception as exc:  # noqa: BLE001 - reported per client, as a remote call would be
                out[cid] = ClientFailure(cid, f"{type(exc).__name__}: {exc}", FailureCause.ERROR)
        return out

    def get_client_states(self):
        return {cid: c.get_state() for cid, c in self._clients.items()}

    def set_client_states(self, states):
        for cid, st in states.items():
            self._clients[cid].set_state(st)

    def close(self) -> None:
        self._clients.clear()
