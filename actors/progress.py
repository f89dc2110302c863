"""Terminal progress of a sweep: trials done / running / pending / failed, and each running
trial's round and latest metrics, printed by a Tune callback in the driver process.

Tune's own status table (``verbose=1``) lists Tune's bookkeeping columns every 30 s; this
prints what an FL sweep needs, at a chosen interval and whenever a trial starts or ends.

Until a trial reports its first round, its line says how far its actors have come
("starting 7 actors, 3/7 ready"), then "round 0/N, actors ready" while the first round runs:
read from Ray's GCS actor table in the driver (the trial's server actor is named after the
trial; its client actors share the trial's placement group), so the trial reports nothing for it.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from ray import cloudpickle, tune

from fedrsu.common import tracking_schema as S

SHOWN_METRICS = (S.TRAIN_LOSS, S.SEEN_EPE3D, S.UNSEEN_EPE3D, S.pfl_mean("epe3d"))
DONE, RUNNING, PENDING, FAILED = "TERMINATED", "RUNNING", "PENDING", "ERROR"


@dataclass
class TrialLine:
    label: str
    status: str
    rounds: int
    result: Mapping[str, Any] = field(default_factory=dict)
    startup: tuple[int, int] | None = None  # (actors ready, actors in all) while it has no round yet


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def trial_line(t: TrialLine, metrics: Sequence[str] = SHOWN_METRICS) -> str:
    r = t.result
    if S.ROUND in r:
        parts = [f"round {int(r[S.ROUND]) + 1}/{t.rounds}"]
    elif t.startup is not None and t.startup[0] < t.startup[1]:
        parts = [f"starting {t.startup[1]} actors, {t.startup[0]}/{t.startup[1]} ready"]
    elif t.startup is not None:
        parts = [f"round 0/{t.rounds}, actors ready"]  # all actors up: the first round runs
    else:
        parts = [f"round -/{t.rounds}"]
    parts += [f"{k} {_fmt(r[k])}" for k in metrics if k in r]
    if S.TIME_ROUND_S in r:
        parts.append(f"{r[S.TIME_ROUND_S]:.1f} s/round")
    return f"  {t.label:<48} " + "  ".join(parts)


def status_block(sweep: str, elapsed_s: float, lines: Sequence[TrialLine], total: int | None = None,
                 metrics: Sequence[str] = SHOWN_METRICS) -> str:
    """One progress report: the counts, then one line per running trial. ``total`` counts the trials
    Tune has not created yet (it creates them lazily) as pending."""
    total = max(total or 0, len(lines))
    count = {s: sum(1 for t in lines if t.status == s) for s in (DONE, RUNNING, FAILED)}
    pending = total - sum(count.values())
    h, rem = divmod(int(elapsed_s), 3600)
    head = (f"[{sweep} {h:02d}:{rem // 60:02d}:{rem % 60:02d}] trials: {count[DONE]} done, {count[RUNNING]} running, "
            f"{pending} pending, {count[FAILED]} failed (of {total})")
    return "\n".join([head, *(trial_line(t, metrics) for t in lines if t.status == RUNNING)])


def actor_states(job_id: str | None = None) -> list[dict[str, Any]]:
    """This job's actors (dead ones included) from Ray's GCS actor table (no dashboard needed):
    ``name``, ``state``, ``group`` (placement group id), ``worker`` (its worker) and ``owner`` (its
    owner's worker), as hex strings."""
    import ray
    from ray._private.state import state
    from ray.core.generated import gcs_pb2

    job = ray.JobID.from_hex(job_id or ray.get_runtime_context().get_job_id())
    out = []
    for raw in state._connect_and_get_accessor().get_actor_table(job, None):
        a = gcs_pb2.ActorTableData.FromString(raw)
        out.append({"name": a.name, "state": gcs_pb2.ActorTableData.ActorState.Name(a.state),
                    "group": a.placement_group_id.hex(), "worker": a.address.worker_id.hex(),
                    "owner": a.owner_address.worker_id.hex()})
    return out


def startup_counts(actors: Sequence[Mapping[str, Any]], server_name: str) -> int:
    """How many of a trial's actors are up: its server actor (named ``server_name``; alive once its
    constructor, which starts the clients, returned) and the client actors beside it in the trial's
    placement group (all but the trial's own actor, the server's owner) that are alive; outside a
    placement group, the live actors the server owns."""
    servers = [a for a in actors if a.get("name") == server_name and a.get("state") != "DEAD"]
    if not servers:
        return 0
    srv = servers[-1]
    if srv.get("group"):
        mine = [a for a in actors if a.get("group") == srv["group"] and a.get("worker") != srv.get("owner")]
    else:
        mine = [srv] + [a for a in actors if srv.get("worker") and a.get("owner") == srv["worker"]]
    return sum(1 for a in mine if a.get("state") == "ALIVE")


def error_line(trial, limit: int = 500) -> str:
    """The first line of the error that ended ``trial`` (the user exception behind Ray's wrapper); "" if unknown."""
    try:  # the driver-side copy: the one in the trial's storage is synced later
        path = getattr(trial, "pickled_error_file", None)
        if path and os.path.exists(path):
            with open(path, "rb") as fh:
                exc = cloudpickle.load(fh)
        else:
            exc = trial.get_pickled_error()
    except Exception:  # noqa: BLE001 - a missing or unreadable error file only costs the reason
        return ""
    if exc is None:
        return ""
    while getattr(exc, "cause", None) is not None:  # Ray wraps a trial's error, which may wrap its server's
        exc = exc.cause
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


class SweepProgress(tune.Callback):
    """Prints :func:`status_block` every ``interval_s`` and on every trial start, end or error."""

    def __init__(self, sweep: str, labels: Sequence[str], rounds: Sequence[int], index_key: str,
                 interval_s: float = 10.0, actors: Sequence[int] | None = None):
        self.sweep, self.labels, self.rounds, self.index_key = sweep, list(labels), list(rounds), index_key
        self.interval_s = interval_s
        self.actors = list(actors) if actors is not None else None  # per trial: its server + client actors
        self._reset()

    def _reset(self) -> None:
        self._t0 = time.monotonic()
        self._last = float("-inf")
        self._results: dict[str, Mapping[str, Any]] = {}
        self._dirty = True

    def __getstate__(self) -> dict[str, Any]:  # pickled with the Tune experiment state; timers start afresh
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def _label(self, trial) -> str:
        i = trial.config.get(self.index_key)
        return f"[{i}] {self.labels[i]}" if isinstance(i, int) and 0 <= i < len(self.labels) else trial.trial_id

    def _print(self, text: str) -> None:
        print(text, file=sys.stdout, flush=True)

    def _startup(self, trials) -> dict[str, tuple[int, int]]:
        """(ready, total) actors of each running trial without a result yet (empty if Ray cannot say)."""
        starting = [t for t in trials if t.status == RUNNING and S.ROUND not in self._results.get(t.trial_id, {})]
        if not starting or self.actors is None:
            return {}
        try:
            from actors.trial import server_actor_name

            table = actor_states()
        except Exception:  # noqa: BLE001 - progress must never stop a sweep
            return {}
        out = {}
        for t in starting:
            i = t.config.get(self.index_key)
            if isinstance(i, int) and 0 <= i < len(self.actors):
                out[t.trial_id] = (min(startup_counts(table, server_actor_name(t.trial_id)), self.actors[i]), self.actors[i])
        return out

    def lines(self, trials) -> list[TrialLine]:
        out = []
        startup = self._startup(trials)
        for t in trials:
            i = t.config.get(self.index_key, 0)
            out.append(TrialLine(self._label(t), t.status, self.rounds[i] if isinstance(i, int) and i < len(self.rounds) else 0,
                                 self._results.get(t.trial_id, {}), startup.get(t.trial_id)))
        return out

    def on_trial_start(self, iteration, trials, trial, **info):
        self._results.pop(trial.trial_id, None)  # a restarted trial starts its actors again
        self._dirty = True

    def on_trial_result(self, iteration, trials, trial, result, **info):
        self._results[trial.trial_id] = result

    def on_trial_complete(self, iteration, trials, trial, **info):
        r = self._results.get(trial.trial_id, {})
        shown = "  ".join(f"{k} {_fmt(r[k])}" for k in SHOWN_METRICS if k in r)
        self._print(f"done    {self._label(trial)}: {int(r.get(S.ROUND, -1)) + 1} rounds  {shown}")
        self._dirty = True

    def on_trial_error(self, iteration, trials, trial, **info):
        why = error_line(trial)
        self._print(f"FAILED  {self._label(trial)}{': ' + why if why else ''} "
                    f"(see {getattr(trial, 'path', None) or trial.trial_id})")
        self._dirty = True

    def on_step_end(self, iteration, trials, **info):
        now = time.monotonic()
        if self._dirty or now - self._last >= self.interval_s:
            self._print(status_block(self.sweep, now - self._t0, self.lines(trials), len(self.labels)))
            self._last, self._dirty = now, False

    def on_experiment_end(self, trials, **info):
        self._print(status_block(self.sweep, time.monotonic() - self._t0, self.lines(trials), len(self.labels)))
