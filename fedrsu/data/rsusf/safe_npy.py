"""Loading RSU-SF's pickled ``.npy`` samples without trusting them.

A released RSU-SF sample is ``np.save`` of a Python dict: an ``.npy`` header for a 0-d object
array followed by a pickle stream. ``np.load(..., allow_pickle=True)`` would run whatever that
pickle names, so this module parses the header itself and unpickles with an allow-list that
only rebuilds numpy arrays, dtypes and scalars plus plain containers (dict, list, tuple, str,
numbers, bytes, None). Any other global (``os.system``, ``builtins.eval``, a class) is refused
with an error naming the file and the global.
"""
from __future__ import annotations

import collections
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

_multiarray = np._core.multiarray  # numpy >= 2; pickles from numpy 1.x name numpy.core.*
_numeric = np._core.numeric
_ALLOWED: dict[tuple[str, str], Any] = {}
for _module in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ALLOWED[(_module, "_reconstruct")] = _multiarray._reconstruct
    _ALLOWED[(_module, "scalar")] = _multiarray.scalar
for _module in ("numpy.core.numeric", "numpy._core.numeric"):
    _ALLOWED[(_module, "_frombuffer")] = _numeric._frombuffer
_ALLOWED[("numpy", "ndarray")] = np.ndarray
_ALLOWED[("numpy", "dtype")] = np.dtype
_ALLOWED[("collections", "OrderedDict")] = collections.OrderedDict
_ALLOWED[("builtins", "set")] = set
_ALLOWED[("builtins", "frozenset")] = frozenset
_ALLOWED[("builtins", "complex")] = complex
_ALLOWED[("builtins", "bytearray")] = bytearray


class UnsafeFileError(ValueError):
    """A sample file is unreadable, not a pickled dict, or names a global outside the allow-list."""

    def __init__(self, path: str | Path, message: str):
        self.path, self.reason = str(path), message
        super().__init__(f"'{path}': {message}")


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, stream: io.BufferedIOBase, path: str):
        super().__init__(stream, encoding="latin1")
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafeFileError(self._path, f"pickle references '{module}.{name}'; only numpy arrays and plain "
                                              "types are allowed in RSU-SF samples") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafeFileError(self._path, "pickle uses persistent ids, which RSU-SF samples never do")


def _unpickle(stream: io.BufferedIOBase, path: str) -> Any:
    try:
        return _RestrictedUnpickler(stream, path).load()
    except UnsafeFileError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            MemoryError, OverflowError) as exc:
        raise UnsafeFileError(path, f"corrupt pickle ({type(exc).__name__}: {exc})") from exc


def load_sample_dict(path: str | Path) -> dict[str, Any]:
    """The dict stored in one RSU-SF sample (``np.save`` of a dict, or a plain pickle of one)."""
    path = str(path)
    try:
        with open(path, "rb") as f:
            head = f.read(6)
            f.seek(0)
            if head == npy_format.MAGIC_PREFIX:
                obj = _load_npy(f, path)
            elif head[:1] == b"\x80":  # a bare pickle (protocol >= 2)
                obj = _unpickle(f, path)
            else:
                raise UnsafeFileError(path, "neither an .npy file nor a pickle")
    except OSError as exc:
        raise UnsafeFileError(path, f"cannot be read ({exc})") from exc
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise UnsafeFileError(path, f"holds {type(obj).__name__}, expected a dict of arrays")
    bad = [k for k in obj if not isinstance(k, str)]
    if bad:
        raise UnsafeFileError(path, f"has non-string keys {bad[:3]}")
    return obj


def _load_npy(f: io.BufferedIOBase, path: str) -> Any:
    try:
        version = npy_format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = npy_format.read_array_header_2_0(f)
        else:
            raise UnsafeFileError(path, f".npy format version {version} is not supported (1.0 and 2.0 are)")
    except ValueError as exc:
        raise UnsafeFileError(path, f"corrupt .npy header ({exc})") from exc
    if dtype != object:
        raise UnsafeFileError(path, f"holds a plain {dtype} array of shape {shape}, expected a pickled dict")
    return _unpickle(f, path)
