"""Numeric command-line options follow the config's one range rule (:func:`~fedrsu.common.configtools.check_number`):
a real number, finite, inside its interval, an integer where an integer is meant.

Each command declares its numeric options in a table, ``{"--points": ("[1, 1000000]", int), ...}``
(``NUMERIC_OPTIONS`` of its module; a test checks that every ``type=int``/``float`` option of every
command is in its table), and calls :func:`check_numeric_options` first thing under
:func:`~fedrsu.common.cli_errors.run_cli`: a value outside is ``error: option '--points': must be an
integer in [1, 1000000], got 0`` and exit status 2. An option whose value is a list (``--cluster-cpus
16,16``) has every item checked.
"""
from __future__ import annotations

import argparse
from typing import Mapping

from fedrsu.common.configtools import Range, check_number

__all__ = ["NumericOptions", "check_numeric_options", "dest_of"]

NumericOptions = Mapping[str, tuple[str, type]]  # "--flag" -> (interval, int | float)


def dest_of(flag: str) -> str:
    """``--max-trials`` -> ``max_trials`` (argparse's attribute of the option)."""
    return flag.lstrip("-").replace("-", "_")


def check_numeric_options(args: argparse.Namespace, options: NumericOptions) -> None:
    """Every numeric option given (not None) lies in its interval; ConfigError naming the option otherwise."""
    for flag, (interval, kind) in options.items():
        value = getattr(args, dest_of(flag), None)
        if value is None:
            continue
        for item in value if isinstance(value, (list, tuple)) else (value,):
            check_number(flag, item, Range.parse(interval), integer=kind is int)
