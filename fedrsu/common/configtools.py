"""Typed loading of frozen dataclasses from plain dicts / YAML.

Every error names the dotted key that caused it (``fl.rounds``), so a typo in a grid
file is reported as ``unknown key 'fl.rondz' (did you mean 'rounds'?)`` instead of a
traceback deep in the training loop.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import types
import typing
from typing import Any, Literal, Mapping, Union, get_args, get_origin, get_type_hints


class ConfigError(ValueError):
    """A configuration key is unknown, has the wrong type, or an invalid value."""

    def __init__(self, key: str, message: str):
        self.key = key
        label = "option" if key.startswith("--") else "config key"  # driver options reuse this error
        super().__init__(f"{label} '{key}': {message}" if key else message)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


# --------------------------------------------------------------------------- numeric ranges
_INTERVAL = re.compile(r"^\s*([\[(])\s*([^,\s]+)\s*,\s*([^,\s]+)\s*([\])])\s*$")


@dataclasses.dataclass(frozen=True)
class Range:
    """A closed, open or half-open interval of allowed numbers; ``inf`` as a bound means unbounded (values stay finite)."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    @classmethod
    def parse(cls, text: str) -> "Range":
        """``"(0, 10]"``, ``"[1, 1000]"``, ``"[0, inf)"``."""
        m = _INTERVAL.match(text)
        if not m:
            raise ValueError(f"not an interval: {text!r} (write e.g. '(0, 10]')")
        lo, hi = float(m.group(2)), float(m.group(3))
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ValueError(f"empty interval: {text!r}")
        return cls(lo, hi, m.group(1) == "(", m.group(4) == ")")

    def __contains__(self, v: float) -> bool:
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def __str__(self) -> str:
        if math.isinf(self.hi):
            return f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"


def _num(v: float) -> str:
    """``0.05``, ``1024``, ``4294967295``; powers of ten from 1e7 as ``1e7``."""
    if v != int(v):
        return f"{v:g}"
    exp = math.log10(abs(v)) if v else 0
    return f"1e{int(exp)}" if exp >= 7 and exp == int(exp) else str(int(v))


def ranged(interval: str, default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose numbers (the value, or every item of a tuple/dict value) lie in ``interval``."""
    meta = {"range": Range.parse(interval)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def check_number(key: str, value: Any, rng: Range | None, integer: bool) -> int | float:
    """The one rule for numeric config values: a real (non-bool) number, finite, inside ``rng``."""
    kind = "an integer" if integer else "a finite number"
    ok = not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
    if ok and isinstance(value, float):
        ok = math.isfinite(value)
    if ok and rng is not None:
        ok = value in rng
    if not ok:
        raise ConfigError(key, f"must be {kind}{f' in {rng}' if rng else ''}, got {_brief(value)}")
    return value if integer else float(value)


def _brief(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_finite(key: str, value: Any) -> None:
    """Untyped values (``fl.hparams``, ``model.options``): every float inside must be finite."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(key, f"must be a finite number, got {value!r}")
    if isinstance(value, Mapping):
        for k, v in value.items():
            check_finite(_join(key, str(k)), v)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_finite(f"{key}[{i}]", v)


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def field_range(f: dataclasses.Field) -> Range | None:
    return f.metadata.get("range")


def check_fields(obj: Any, prefix: str) -> None:
    """Validate every field of dataclass ``obj`` against its annotation and declared range.

    Called from ``__post_init__``, so a config built in code is held to the same rule as one
    loaded from YAML; fields that are dataclasses themselves validate in their own ``__post_init__``.
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            continue
        coerce(tp, getattr(obj, f.name), _join(prefix, config_key(f)), field_range(f))


def config_key(f: dataclasses.Field) -> str:
    """The key of a dataclass field in YAML and dotted keys: its name, or ``metadata["key"]`` for a name Python
    reserves (``fl.async`` is ``FLConfig.async_``)."""
    return f.metadata.get("key", f.name)


def from_dict(cls: type, data: Mapping[str, Any] | None, prefix: str = "", build: bool = True) -> Any:
    """Build dataclass ``cls`` from ``data``; unknown keys and bad values raise ConfigError.

    ``build=False`` checks only the keys present (names, types, ranges) and returns them as a
    dict: for partial configs (a preset, a grid's base, one ``--set``) whose missing keys come later.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, f"expected a mapping, got {type(data).__name__}")
    hints = _hints(cls)
    fields = {config_key(f): f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(_join(prefix, str(key)), f"unknown key{hint}; known keys: {', '.join(sorted(fields))}")
    kwargs = {}
    for key, field in fields.items():
        if key in data:
            kwargs[field.name] = coerce(hints[field.name], data[key], _join(prefix, key), field_range(field), build)
        elif build and field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(_join(prefix, key), "required key is missing")
    if not build:
        return kwargs
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(prefix, str(exc)) from exc


def coerce(tp: Any, value: Any, key: str, rng: Range | None = None, build: bool = True) -> Any:
    """Check/convert ``value`` against type annotation ``tp``; numbers (also inside tuples and
    dicts) must be finite and inside ``rng``."""
    origin = get_origin(tp)
    if tp is Any:
        check_finite(key, value)
        return value
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        return from_dict(tp, value, key, build)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(key, "must not be null")
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(arg, value, key, rng, build)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        wants = [_expectation(e, key) for e in errors]
        wants[1:] = [w.removeprefix("must be ") for w in wants[1:]]
        raise ConfigError(key, f"{' or '.join(wants)}, got {_brief(value)}")
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(key, f"must be one of {list(allowed)}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(args[0], v, f"{key}[{i}]", rng, build) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
        return tuple(coerce(a, v, f"{key}[{i}]", rng, build) for i, (a, v) in enumerate(zip(args, value)))
    if origin in (dict, Mapping, typing.Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        args = get_args(tp) or (str, Any)
        return {str(k): coerce(args[1], v, _join(key, str(k)), rng, build) for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(key, f"expected true/false, got {value!r}")
    if tp is int or tp is float:
        return check_number(key, value, rng, integer=tp is int)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(key, f"unsupported type {tp!r}")


def _numeric_kind(tp: Any) -> str | None:
    """``int``/``float`` when annotation ``tp`` holds numbers (directly, optional, or as tuple/dict items)."""
    if tp is int or tp is float:
        return tp.__name__
    for arg in get_args(tp):
        kind = _numeric_kind(arg)
        if kind:
            return kind
    return None


def range_table(cls: type, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted key, int|float, range)`` of every numeric field of ``cls`` and the dataclasses inside it."""
    rows = []
    for f in dataclasses.fields(cls):
        tp, key = _hints(cls)[f.name], _join(prefix, config_key(f))
        inner = [a for a in (tp, *get_args(tp)) if dataclasses.is_dataclass(a)]
        if inner:
            rows += range_table(inner[0], key + (".<name>" if get_origin(tp) is dict else ""))
        elif _numeric_kind(tp):
            rng = field_range(f)
            rows.append((key, _numeric_kind(tp), str(rng) if rng else "finite (no range declared)"))
    return rows


def _expectation(err: ConfigError, key: str) -> str:
    """What one alternative of a union expects: ``must be an integer in [1, 10]`` of its error's message."""
    text = str(err).removeprefix(f"config key '{key}': ").removeprefix(f"option '{key}': ")
    return text.rsplit(", got ", 1)[0]


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain dict/list structure (YAML/JSON friendly)."""
    if dataclasses.is_dataclass(obj):
        return {config_key(f): to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> ``{"a.b": v}`` (lists are kept as values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = _join(prefix, str(k))
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``d['a']['b'] = value`` for ``dotted='a.b'``, creating levels as needed."""
    parts = dotted.split(".")
    cur = d
    for p in parts[:-1]:
        nxt = cur.get(p)
        if nxt is None:
            nxt = cur[p] = {}
        elif not isinstance(nxt, dict):
            raise ConfigError(dotted, f"'{p}' is a value, not a section")
        cur = nxt
    cur[parts[-1]] = value


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; ``over`` wins. Neither input is modified."""
    out = {k: (deep_merge(v, {}) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = deep_merge(v, {}) if isinstance(v, Mapping) else v
    return out
