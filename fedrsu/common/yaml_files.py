"""The one way fedrsu reads YAML (grid files, presets, configs, ``--set`` values): bounded and strict.

* **Strict**: a key written twice in one mapping is an error naming the key and both lines (PyYAML
  alone keeps the last one silently: a second ``fl:`` in a grid's ``base`` would replace the first).
* **Bounded**: a file is read only when it is a regular file (not a directory, a device such as
  ``/dev/zero`` or a fifo, which would block or never end) of at most :data:`MAX_YAML_BYTES`;
  anchors may be set but aliases (``*name``) are refused, so no file expands to more than it holds
  (a "billion laughs" file of nested aliases is a few hundred bytes).

Errors are :class:`~fedrsu.common.configtools.ConfigError` naming the file and line, so every command
reports them as one ``error:`` line with exit status 2.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml

from fedrsu.common.configtools import ConfigError

__all__ = ["MAX_YAML_BYTES", "StrictLoader", "load_yaml_file", "load_yaml_text"]

MAX_YAML_BYTES = 1024 * 1024  # the shipped grids are a few KiB; a config artifact well under 64 KiB


class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses aliases and keys repeated within one mapping."""

    def compose_node(self, parent, index):  # noqa: ANN001 - PyYAML's signature
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, f"alias '*{event.anchor}': fedrsu's YAML files take no aliases; "
                "write the value out where it is used", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):  # noqa: ANN001 - PyYAML's signature
        if isinstance(node, yaml.MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    if key in first_line:
                        raise _DuplicateKey(key, first_line[key], key_node.start_mark)
                except TypeError:  # an unhashable key: PyYAML's own error says so
                    break
                first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


class _DuplicateKey(yaml.constructor.ConstructorError):
    def __init__(self, key: Any, first_line: int, mark: yaml.Mark):
        self.key, self.first_line = key, first_line
        super().__init__(None, None, f"key {key!r} is repeated (first at line {first_line}, again at line "
                                     f"{mark.line + 1}); YAML would keep only the last: write each key once "
                                     "(merge the two entries)", mark)


def _error(source: str, exc: yaml.YAMLError) -> ConfigError:
    mark = getattr(exc, "problem_mark", None)
    where = f"{source} line {mark.line + 1}" if mark is not None else source
    problem = " ".join((getattr(exc, "problem", None) or str(exc)).split())
    if isinstance(exc, _DuplicateKey):
        err = ConfigError("", f"{where}: {problem}")
        err.key = str(exc.key)
        return err
    context = " ".join((getattr(exc, "context", None) or "").split())
    return ConfigError("", f"{where}: invalid YAML: {problem}" + (f" ({context})" if context else ""))


def load_yaml_text(text: str, source: str) -> Any:
    """``text`` parsed strictly (``source`` names it in an error: a file, ``--set fl.rounds=5``)."""
    if len(text) > MAX_YAML_BYTES:
        raise ConfigError("", f"{source}: {len(text):,} characters of YAML, more than the {MAX_YAML_BYTES:,} read")
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - StrictLoader is a SafeLoader
    except yaml.YAMLError as exc:
        raise _error(source, exc) from exc


def check_regular_file(path: Path, what: str, limit: int = MAX_YAML_BYTES) -> int:
    """``path`` is a regular file of at most ``limit`` bytes (its size); checked without opening it, so a
    fifo never blocks and a device is never read."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ConfigError("", f"cannot read {what} {path}: {exc.strerror or exc}") from exc
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError("", f"{what} {path} is a directory; give a .yaml file")
    if not stat.S_ISREG(st.st_mode):
        kind = "a fifo" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(
            st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file"
        raise ConfigError("", f"{what} {path} is {kind}, not a regular file; give a .yaml file")
    if st.st_size > limit:
        raise ConfigError("", f"{what} {path} has {st.st_size:,} bytes, more than the {limit:,} a {what} may hold")
    return st.st_size


def load_yaml_file(path: str | Path, what: str = "YAML file") -> Any:
    """The YAML document in ``path`` (None when it is empty), read strictly and within bounds."""
    path = Path(path)
    check_regular_file(path, what)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_YAML_BYTES + 1)
    except OSError as exc:
        raise ConfigError("", f"cannot read {what} {path}: {exc.strerror or exc}") from exc
    if len(raw) > MAX_YAML_BYTES:  # it grew after the check
        raise ConfigError("", f"{what} {path} has more than the {MAX_YAML_BYTES:,} bytes a {what} may hold")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"{what} {path}: not UTF-8 text (byte {exc.start}); save it as UTF-8") from exc
    return load_yaml_text(text, str(path))
