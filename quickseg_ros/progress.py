"""Progress lines for long work: done/total, rate and ETA, printed at most every few seconds."""
from __future__ import annotations

import sys
import time
from typing import Optional, TextIO


def format_duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    if seconds >= 60:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds}s"


class Progress:
    def __init__(self, phase: str, total: Optional[float], unit: str = "items", interval_s: float = 2.0,
                 stream: Optional[TextIO] = None, show_rate: bool = True):
        """``show_rate=False`` for a time budget (done = seconds elapsed), whose rate says nothing."""
        self.phase, self.total, self.unit, self.show_rate = phase, total, unit, show_rate
        self.interval_s, self.stream = interval_s, stream  # None: sys.stdout as it is when printing
        self.start = time.monotonic()
        self._last_print = 0.0
        self.done = 0.0

    def line(self, extra: str = "") -> str:
        elapsed = time.monotonic() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        parts = [f"[{self.phase}]"]
        if self.total:
            parts.append(f"{self.done:.0f}/{self.total:.0f} {self.unit} ({100.0 * self.done / self.total:.0f}%)")
        else:
            parts.append(f"{self.done:.0f} {self.unit}")
        if self.show_rate:
            parts.append(f"{rate:.1f} {self.unit}/s")
        if self.total and rate > 0:
            parts.append(f"ETA {format_duration((self.total - self.done) / rate)}")
        if self.show_rate:
            parts.append(f"elapsed {format_duration(elapsed)}")
        if extra:
            parts.append(extra)
        return "  ".join(parts)

    def update(self, done: float, extra: str = "", force: bool = False) -> None:
        self.done = done
        now = time.monotonic()
        if force or now - self._last_print >= self.interval_s:
            self._last_print = now
            print(self.line(extra), file=self.stream or sys.stdout, flush=True)
