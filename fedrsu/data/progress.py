"""A dependency-free progress bar for the data commands (stderr; one line per update off a TTY)."""
from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``with Progress(total, label) as bar: ... bar.advance()``."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 28, unit: str = "files"):
        self.total, self.label, self.width, self.unit = max(0, total), label, width, unit
        self.stream = stream or sys.stderr
        self.done = 0
        self.start = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0

    def __enter__(self) -> "Progress":
        self._draw(force=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self._draw(force=True)
        if self._tty:
            self.stream.write("\n")
        self.stream.flush()

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._draw()

    def line(self) -> str:
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        rate = self.done / max(time.perf_counter() - self.start, 1e-9)
        return (f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] "
                f"{self.done}/{self.total} {self.unit} {rate:.1f}/s")

    def _draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < (0.1 if self._tty else 5.0) and self.done < self.total:
            return
        self._last = now
        if self._tty:
            self.stream.write("\r" + self.line())
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()
