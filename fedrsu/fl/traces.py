"""Availability and bandwidth traces on the simulated clock (``fl.stragglers.trace``), for both FL modes.

A trace says, per client or per latency profile, when it is online and, optionally, its bandwidth over time;
it replaces the profile's per-round availability draw and its fixed bandwidth. The file format is plain CSV
(one row per interval, times in simulated seconds; a target's rows need not be sorted)::

    target,kind,start_s,end_s,value
    rural,online,0,3000,
    rural,online,3600,86400,
    rural,up_mbps,0,43200,2.5
    pop/00042,online,0,600,

``target`` is a client id or a profile name (a client's own rows win over its profile's, kind by kind);
``kind`` is ``online`` (an interval it is reachable; ``value`` empty), ``up_mbps`` or ``down_mbps`` (the
bandwidth over the interval; outside every interval the profile's own). A trace covers ``[0, horizon)``,
its largest ``end_s``, and repeats after it (a day's trace is every day's). A target with no ``online``
rows keeps its profile's availability. ``fl.stragglers.trace: rsu`` generates one instead, per client from
its profile, seeded (:func:`rsu_trace`): fibre RSUs (uplink of 50 Mbit/s or more) are online but for rare
short outages; cellular RSUs have longer outages and a diurnal uplink congestion (down to 30 % at the evening
peak). FedScale's traces convert to this format with ``python -m fedrsu.traces import-fedscale``.

A client is started only while online, and one that goes offline before it would finish is dropped
(:meth:`TraceBook.online_until`).
"""
from __future__ import annotations

import bisect
import csv
import io
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from fedrsu.common.configtools import ConfigError
from fedrsu.common.seeding import stable_seed
from fedrsu.config.stragglers import LatencyProfile, StragglerConfig

COLUMNS = ("target", "kind", "start_s", "end_s", "value")
KINDS = ("online", "up_mbps", "down_mbps")
GENERATED = "rsu"  # fl.stragglers.trace's name of the built-in generator
DAY_S = 86400.0
FIBRE_MBPS = 50.0  # a profile uploading this fast or faster is a fibre RSU to the generator


class TraceError(ValueError):
    """A trace file that is not in the format (names the file, the row and the column)."""

    def __init__(self, where: str, message: str):
        super().__init__(f"trace {where}: {message}")


@dataclass
class Series:
    """One target's intervals of one kind, sorted, with their values (online: 1)."""

    starts: list[float] = field(default_factory=list)
    ends: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)

    def add(self, start: float, end: float, value: float) -> None:
        self.starts.append(start)
        self.ends.append(end)
        self.values.append(value)

    def sort(self) -> None:
        order = sorted(range(len(self.starts)), key=lambda i: self.starts[i])
        self.starts, self.ends, self.values = ([v[i] for i in order] for v in (self.starts, self.ends, self.values))

    def at(self, t: float) -> int | None:
        """The interval holding ``t`` (None: none)."""
        i = bisect.bisect_right(self.starts, t) - 1
        return i if i >= 0 and t < self.ends[i] else None


@dataclass
class Trace:
    """Targets (client ids or profile names) -> kind -> :class:`Series`, over ``[0, horizon_s)``, repeating."""

    series: dict[str, dict[str, Series]] = field(default_factory=dict)
    horizon_s: float = DAY_S

    def add(self, target: str, kind: str, start: float, end: float, value: float = 1.0) -> None:
        self.series.setdefault(target, {}).setdefault(kind, Series()).add(start, end, value)

    def finish(self) -> "Trace":
        ends = [e for kinds in self.series.values() for s in kinds.values() for e in s.ends]
        self.horizon_s = max(ends, default=DAY_S)
        for kinds in self.series.values():
            for s in kinds.values():
                s.sort()
        return self

    def rows(self) -> Iterable[tuple[str, str, float, float, float | None]]:
        for target in sorted(self.series):
            for kind in KINDS:
                s = self.series[target].get(kind)
                for a, b, v in zip(s.starts, s.ends, s.values) if s else ():
                    yield target, kind, a, b, None if kind == "online" else v

    def to_csv(self) -> str:
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(COLUMNS)
        for target, kind, a, b, v in self.rows():
            w.writerow([target, kind, repr(float(a)), repr(float(b)), "" if v is None else repr(float(v))])
        return out.getvalue()


def _number(text: str, where: str, column: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise TraceError(where, f"column {column}: {text!r} is not a number") from None
    if not math.isfinite(x) or x < 0:
        raise TraceError(where, f"column {column}: {text!r} must be a finite number >= 0")
    return x


def read_trace(path: str | Path) -> Trace:
    """A trace file (the format above); :class:`TraceError` names the file, row and column of what is wrong."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise TraceError(str(path), f"cannot be read ({exc.strerror or exc})") from exc
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != COLUMNS:
        raise TraceError(str(path), f"the first row must be the header {','.join(COLUMNS)}, got {header}")
    trace = Trace()
    for n, row in enumerate(reader, start=2):
        where = f"{path}, row {n}"
        if not row:
            continue
        if len(row) != len(COLUMNS):
            raise TraceError(where, f"has {len(row)} columns, the format has {len(COLUMNS)}")
        target, kind, start, end, value = (c.strip() for c in row)
        if not target:
            raise TraceError(where, "column target is empty")
        if kind not in KINDS:
            raise TraceError(where, f"column kind: {kind!r} is not one of {', '.join(KINDS)}")
        a, b = _number(start, where, "start_s"), _number(end, where, "end_s")
        if b <= a:
            raise TraceError(where, f"end_s {b:g} must be after start_s {a:g}")
        v = 1.0 if kind == "online" else _number(value, where, "value")
        if kind != "online" and v <= 0:
            raise TraceError(where, f"column value: a bandwidth must be > 0 Mbit/s, got {value!r}")
        trace.add(target, kind, a, b, v)
    return trace.finish()


def write_trace(trace: Trace, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(trace.to_csv())
    return path


# --------------------------------------------------------------------------- the built-in generator
def rsu_trace(client: str, profile: LatencyProfile, seed: int, horizon_s: float = DAY_S) -> Trace:
    """One client's day, seeded by (seed, client): a fibre RSU (uplink >= 50 Mbit/s) is online but for outages
    of about 2 minutes every 12 hours on average; a cellular one has outages of about 15 minutes every 2 hours
    and an uplink that follows a diurnal congestion curve (30 % of its profile's at 19:00, 100 % at 04:00), in
    hourly steps. A profile's ``availability`` below 1 lengthens the outages so that the online share is about it."""
    rng = np.random.default_rng(stable_seed("trace-rsu", seed, client))
    fibre = profile.up_mbps >= FIBRE_MBPS
    gap_s, outage_s = (43200.0, 120.0) if fibre else (7200.0, 900.0)
    if profile.availability < 1.0:  # online share = gap / (gap + outage)
        outage_s = max(outage_s, gap_s * (1.0 - profile.availability) / max(profile.availability, 1e-3))
    trace, t = Trace(), 0.0
    while t < horizon_s:
        on = float(rng.exponential(gap_s))
        trace.add(client, "online", t, min(t + on, horizon_s))
        t += on + float(rng.exponential(outage_s))
    if not fibre:
        for hour in range(int(math.ceil(horizon_s / 3600.0))):
            load = 0.5 * (1.0 + math.cos(2.0 * math.pi * ((hour % 24) - 19) / 24.0))  # 1 at 19:00, 0 at 07:00
            a = hour * 3600.0
            trace.add(client, "up_mbps", a, min(a + 3600.0, horizon_s), profile.up_mbps * (1.0 - 0.7 * load))
    trace.finish()
    trace.horizon_s = horizon_s
    return trace


# --------------------------------------------------------------------------- lookups on the clock
class TraceBook:
    """The run's trace, looked up per client: its own rows, else its profile's, else none (the profile rules)."""

    def __init__(self, cfg: StragglerConfig, seed: int, trace: Trace | None = None):
        self.cfg, self.seed = cfg, seed
        self.generated = cfg.trace == GENERATED
        self.trace = trace
        self._cache: dict[str, dict[str, Series]] = {}

    def _kinds(self, client: str) -> tuple[dict[str, Series], float]:
        if self.generated:
            got = self._cache.get(client)
            if got is None:
                got = rsu_trace(client, self.cfg.profile(client), self.seed).series.get(client, {})
                self._cache[client] = got
            return got, DAY_S
        own = self.trace.series.get(client, {})
        prof = self.trace.series.get(self.cfg.assign.get(client, self.cfg.default_profile), {})
        return {**prof, **own}, self.trace.horizon_s

    def has_availability(self, client: str) -> bool:
        return "online" in self._kinds(client)[0]

    def online_until(self, client: str, t: float) -> float | None:
        """When ``client``, online at ``t``, goes offline (inf: never within the trace); None: offline at ``t``.
        A client without ``online`` rows is always online here (its profile's availability then applies)."""
        kinds, horizon = self._kinds(client)
        s = kinds.get("online")
        if s is None:
            return math.inf
        base = math.floor(t / horizon) * horizon
        i = s.at(t - base)
        return None if i is None else base + s.ends[i]

    def mbps(self, client: str, kind: str, t: float) -> float:
        """``up_mbps`` or ``down_mbps`` of ``client`` at ``t`` (its profile's outside the trace's intervals)."""
        kinds, horizon = self._kinds(client)
        s = kinds.get(kind)
        i = None if s is None else s.at(t - math.floor(t / horizon) * horizon)
        return getattr(self.cfg.profile(client), kind) if i is None else s.values[i]


def trace_book(cfg: StragglerConfig, seed: int) -> TraceBook | None:
    """The run's traces (``fl.stragglers.trace``: a file, the built-in ``rsu`` generator), or None."""
    if cfg.trace is None:
        return None
    if cfg.trace == GENERATED:
        return TraceBook(cfg, seed)
    try:
        return TraceBook(cfg, seed, read_trace(cfg.trace))
    except TraceError as exc:
        raise ConfigError("fl.stragglers.trace", str(exc)) from exc


# --------------------------------------------------------------------------- FedScale's traces
class _PlainUnpickler(pickle.Unpickler):
    """Unpickles plain data only: dicts, lists, tuples, numbers, strings, bools and None (no class at all)."""

    def find_class(self, module: str, name: str) -> Any:
        raise pickle.UnpicklingError(f"refused: the pickle names {module}.{name}; a trace holds plain data only")


def load_plain_pickle(path: str | Path) -> Any:
    """A pickle of plain data (FedScale's trace files), refusing anything that would build an object."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return _PlainUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as exc:
        raise TraceError(str(path), f"is not a pickle of plain data ({exc})") from exc


def _fedscale_id(key: Any) -> str:
    return f"pop/{int(key):05d}"


def from_fedscale(behave: Mapping[Any, Any], capacity: Mapping[Any, Any] | None = None,
                  where: str = "FedScale trace") -> Trace:
    """FedScale's ``client_behave_trace`` (client -> ``{"active": [...], "inactive": [...], "finish_time": s}``: it
    comes online at each ``active[i]`` and goes off at ``inactive[i]``, the pattern repeating every
    ``finish_time``) and, optionally, ``client_device_capacity`` (client -> ``{"communication": kbit/s, ...}``: the
    bandwidth, both ways), as a trace of the population ids ``pop/<client:05d>``."""
    trace = Trace()
    horizon = 0.0
    for key, entry in behave.items():
        if not isinstance(entry, Mapping) or "active" not in entry or "inactive" not in entry:
            raise TraceError(where, f"client {key!r}: expected a mapping with 'active' and 'inactive' lists")
        client = _fedscale_id(key)
        on, off = list(entry["active"]), list(entry["inactive"])
        end = float(entry.get("finish_time", max([*on, *off], default=0.0)))
        horizon = max(horizon, end)
        for i, a in enumerate(on):
            b = float(off[i]) if i < len(off) else end
            if b > float(a):
                trace.add(client, "online", float(a), b)
    for key, entry in (capacity or {}).items():
        kbps = entry.get("communication") if isinstance(entry, Mapping) else None
        if kbps is None:
            raise TraceError(where, f"capacity of client {key!r}: expected a mapping with 'communication' (kbit/s)")
        for kind in ("up_mbps", "down_mbps"):
            trace.add(_fedscale_id(key), kind, 0.0, max(horizon, 1.0), float(kbps) / 1000.0)
    trace.finish()
    return trace
