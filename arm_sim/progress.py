"""A small progress bar with rate and ETA (stderr; one line per 10 % when not a terminal)."""

from __future__ import annotations

import sys
import time
from typing import Optional, TextIO


def _fmt(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{(seconds % 3600) // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


class Progress:
    """progress = Progress(total, "label"); progress.update(done, note=""); progress.close()."""

    def __init__(self, total: int, label: str, stream: Optional[TextIO] = None, width: int = 28,
                 enabled: bool = True):
        self.total = max(1, int(total))
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.enabled = enabled
        self.start = time.perf_counter()
        self.done = 0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1
        self._last_draw = 0.0

    def update(self, done: Optional[int] = None, note: str = "") -> None:
        self.done = self.done + 1 if done is None else int(done)
        if not self.enabled:
            return
        now = time.perf_counter()
        frac = min(1.0, self.done / self.total)
        elapsed = now - self.start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("inf")
        line = (f"{self.label} [{'#' * int(frac * self.width):<{self.width}}] {self.done}/{self.total} "
                f"{100 * frac:3.0f}%  {_fmt(elapsed)} elapsed, ETA {_fmt(eta)}" + (f"  {note}" if note else ""))
        if self._tty:
            if now - self._last_draw > 0.1 or self.done >= self.total:
                self.stream.write("\r" + line[:160].ljust(100))
                self.stream.flush()
                self._last_draw = now
        else:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()

    def close(self, note: str = "") -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()
        if self.enabled and note:
            self.stream.write(f"{self.label}: {note}\n")
