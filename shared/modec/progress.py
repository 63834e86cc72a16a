"""A progress bar for long offline commands (mining frames, training encoders).

On a terminal it redraws one line; otherwise (a log file, CI) it writes a line at every tenth of
the way, so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 30) -> None:
        self.total, self.label, self.width = max(1, total), label, width
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty()
        self.started = time.monotonic()
        self._tenth = -1

    def update(self, done: int, note: str = "") -> None:
        share = min(1.0, done / self.total)
        elapsed = time.monotonic() - self.started
        eta = elapsed / share - elapsed if share > 0 else float("nan")
        filled = int(share * self.width)
        line = (
            f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} "
            f"{elapsed:.0f}s elapsed, {eta:.0f}s left {note}"
        ).rstrip()
        if self.interactive:
            self.stream.write("\r" + line + "\033[K")
        elif int(share * 10) > self._tenth:
            self._tenth = int(share * 10)
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.interactive:
            self.stream.write("\n")
            self.stream.flush()
