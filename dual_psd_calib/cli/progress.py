"""A progress bar on stderr for long CLI work, drawn only on a terminal (stdout stays clean for --json)."""

from __future__ import annotations

import sys
import time


class Progress:
    """``Progress("cross-validation", total)``; ``update(done)``; ``close()``. Silent when stderr is not a tty."""

    def __init__(self, what: str, total: int, *, stream=None, width: int = 30, force: bool = False):
        self.what, self.total, self.width = what, max(int(total), 1), width
        self.stream = stream or sys.stderr
        self.enabled = force or (hasattr(self.stream, "isatty") and self.stream.isatty())
        self.t0 = time.monotonic()
        self.done = 0
        self.update(0)

    def update(self, done: int) -> None:
        self.done = min(int(done), self.total)
        if not self.enabled:
            return
        filled = int(self.width * self.done / self.total)
        elapsed = time.monotonic() - self.t0
        self.stream.write(f"\r{self.what} [{'#' * filled}{'.' * (self.width - filled)}] "
                          f"{self.done}/{self.total} {elapsed:5.1f} s")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
