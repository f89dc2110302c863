"""How a command-line entry point reports errors: one ``error: ...`` line, exit status 2 for bad input.

``run_cli(body, verbose=...)`` runs a CLI's work and turns what it raises into

* bad input (a wrong option, file or path: :class:`UsageError`, the ``ValueError`` subclasses the
  package raises for bad files and options such as ``ConfigError`` or ``ShardError``, a
  ``LookupError`` such as a missing experiment, a missing / unwritable / wrong-kind path):
  ``error: <what>, <where> (<fix>)`` on stderr and exit status 2;
* anything else (a bug): ``error: internal error: <type>: <message> (rerun with --verbose for the
  traceback)`` and exit status 1;
* Ctrl+C: ``interrupted`` and exit status 130.

``--verbose`` adds the traceback. The path checks (:func:`check_out_dir`, :func:`check_in_dir`)
run before a command writes anything. Standard library only, so every layer may import it.
"""
from __future__ import annotations

import errno
import os
import sys
import traceback
from pathlib import Path
from typing import Callable

__all__ = ["UsageError", "bad_input_message", "check_in_dir", "check_out_dir", "run_cli"]

_OS_FIXES: dict[type[OSError], str] = {
    FileNotFoundError: "check the path",
    NotADirectoryError: "a file is where a directory is expected; give a directory path",
    IsADirectoryError: "a directory is where a file is expected; give a file path",
    FileExistsError: "move the existing file away or give another path",
    PermissionError: "fix its permissions or give a location you can write",
}
_ERRNO_FIXES = {errno.ENOSPC: "free disk space, then rerun", errno.EDQUOT: "free disk space, then rerun",
                errno.EROFS: "give a location on a writable file system"}


class UsageError(Exception):
    """Bad input: ``what`` went wrong, ``where`` (the option and its value), and the ``fix``."""

    def __init__(self, what: str, where: str, fix: str):
        self.what, self.where, self.fix = what, where, fix
        super().__init__(f"{what}, {where} ({fix})")


def _os_message(exc: OSError) -> str | None:
    fix = next((f for cls, f in _OS_FIXES.items() if isinstance(exc, cls)), None) or _ERRNO_FIXES.get(exc.errno)
    if fix is None:
        return None
    if exc.filename is None:  # raised with a message of its own ("no shards found under ...")
        return f"{exc} ({fix})"
    where = f"'{exc.filename}'" + (f" -> '{exc.filename2}'" if exc.filename2 else "")
    return f"{exc.strerror or type(exc).__name__}, {where} ({fix})"


def bad_input_message(exc: BaseException) -> str | None:
    """The one-line message of an error caused by bad input, or None for an unexpected error (a bug)."""
    if isinstance(exc, UsageError):
        return str(exc)
    if isinstance(exc, OSError):
        return _os_message(exc)
    if isinstance(exc, ValueError) and type(exc) is not ValueError:  # ConfigError, ShardError, ...: the package's own
        return str(exc)
    if isinstance(exc, LookupError) and not isinstance(exc, (KeyError, IndexError)):  # KeyError / IndexError: bugs
        return str(exc)
    return None


def _one_line(text: str, limit: int | None = None) -> str:
    line = " ".join(text.split())
    return line if limit is None or len(line) <= limit else line[: limit - 3] + "..."


def run_cli(body: Callable[[], int], *, verbose: bool = False,
            explain: Callable[[BaseException], str | None] | None = None) -> int:
    """Run ``body`` (a CLI's work, returning its exit status) and report what it raises as one
    ``error:`` line. ``explain(exc)`` may name further bad-input errors (a CLI's own libraries).
    MLflow's artifact progress bars are off (unless the user set them): one bar per small artifact a
    table reads would bury the CLI's own output."""
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    try:
        return body()
    except KeyboardInterrupt:
        if verbose:
            traceback.print_exc()
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - every error becomes one line; --verbose keeps the traceback
        message = bad_input_message(exc) or (explain(exc) if explain is not None else None)
        if verbose:
            traceback.print_exc()
        if message is not None:
            print(f"error: {_one_line(message)}", file=sys.stderr)
            return 2
        print(f"error: internal error: {type(exc).__name__}: {_one_line(str(exc), 400)} "
              f"({'the traceback is above' if verbose else 'rerun with --verbose for the traceback'})", file=sys.stderr)
        return 1


def check_out_dir(path: str | Path, option: str) -> Path:
    """``path`` is a directory that exists or can be created, and can be written; nothing is created."""
    path = Path(path)
    where = f"{option} '{path}'"
    if path.exists():
        if not path.is_dir():
            raise UsageError("output directory is an existing file", where,
                             "give a directory path (a missing one is created) or move the file away")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError("output directory is not writable", where,
                             "fix its permissions or give a directory you can write")
        return path
    existing = next(p for p in path.absolute().parents if p.exists())
    if not existing.is_dir():
        raise UsageError(f"output directory cannot be created: '{existing}' is a file", where,
                         "give a path that is not under a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"output directory cannot be created: '{existing}' is not writable", where,
                         "fix its permissions or give a directory you can write")
    return path


def check_in_dir(path: str | Path, option: str, fix: str) -> Path:
    """``path`` is an existing, readable directory."""
    path = Path(path)
    where = f"{option} '{path}'"
    if not path.exists():
        raise UsageError("no such directory", where, fix)
    if not path.is_dir():
        raise UsageError("not a directory (it is a file)", where, fix)
    if not os.access(path, os.R_OK | os.X_OK):
        raise UsageError("directory is not readable", where, "fix its permissions")
    return path
