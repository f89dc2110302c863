"""FL algorithms, one small file each; importing this package registers them all.

The lookups (:func:`algorithm_names`, :func:`algorithm_entry`, :func:`build_algorithm`) live
here, above the registrations, so the hook library (:mod:`fedrsu.fl.algorithm`) never imports
the algorithms built from it. ``python -m fedrsu.fl.algorithms`` lists every algorithm with its
hyperparameters.
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any, Mapping


from fedrsu.fl.algorithm import Algorithm, AlgorithmEntry, registered
from fedrsu.common.configtools import ConfigError, Range, check_number

for _mod in pkgutil.iter_modules(__path__):
    if not _mod.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod.name}")


def algorithm_names(ordered: bool = False) -> list[str]:
    """Registered names, alphabetically, or (``ordered``) in the paper's table order."""
    entries = registered()
    if ordered:
        return sorted(entries, key=lambda n: (entries[n].order, n))
    return sorted(entries)


def algorithm_entry(name: str) -> AlgorithmEntry:
    entries = registered()
    if name not in entries:
        raise ConfigError("fl.algorithm", f"unknown algorithm '{name}'; registered: {', '.join(sorted(entries))}")
    return entries[name]


def build_algorithm(name: str, hparams: Mapping[str, Any] | None = None) -> Algorithm:
    """Build a registered algorithm; unknown hyperparameters raise ConfigError naming the key."""
    entry = algorithm_entry(name)
    given = dict(hparams or {})
    known = {h.name: h for h in entry.hparams}
    for k, v in given.items():
        if k not in known:
            raise ConfigError(f"fl.hparams.{k}", f"algorithm '{name}' has no hyperparameter '{k}'; it has: {', '.join(known) or 'none'}")
        h = known[k]
        if isinstance(h.default, (int, float)) and not isinstance(h.default, bool):
            given[k] = check_number(f"fl.hparams.{k}", v, Range.parse(h.range) if h.range else None,
                                    integer=isinstance(h.default, int))
    values = {h.name: given.get(h.name, h.default) for h in entry.hparams}
    try:
        algo = entry.builder(**values)
    except ValueError as exc:
        raise ConfigError("fl.hparams", f"algorithm '{name}': {exc}") from exc
    return algo
