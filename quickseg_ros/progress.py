"""Progress lines for long work: done/total, rate and ETA, printed at most every few seconds;
for work run to a wall-clock budget, the time left and the work done in it."""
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


class _PrintedAtIntervals:
    """A progress line printed at most every ``interval_s`` (or when forced), to ``stream``."""

    def __init__(self, interval_s: float, stream: Optional[TextIO], last_print: Optional[float]):
        self.interval_s, self.stream = interval_s, stream  # None: sys.stdout as it is when printing
        self._last_print = last_print  # None: the first update prints

    def _print(self, now: float, force: bool, line) -> None:
        if force or self._last_print is None or now - self._last_print >= self.interval_s:
            self._last_print = now
            print(line(), file=self.stream or sys.stdout, flush=True)


class Progress(_PrintedAtIntervals):
    def __init__(self, phase: str, total: Optional[float], unit: str = "items", interval_s: float = 2.0,
                 stream: Optional[TextIO] = None, show_rate: bool = True):
        """``show_rate=False`` where done counts seconds of the caller's own clock, whose rate says nothing
        (a run to a wall-clock budget takes BudgetProgress, which reads the clock itself)."""
        super().__init__(interval_s, stream, last_print=0.0)
        self.phase, self.total, self.unit, self.show_rate = phase, total, unit, show_rate
        self.start = time.monotonic()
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
        self._print(time.monotonic(), force, lambda: self.line(extra))


class BudgetProgress(_PrintedAtIntervals):
    """Progress through a wall-clock budget (a training run for N minutes): the time used and
    left, the work done and its rate. It reads its own clock at each update, so a line printed
    after the first step cannot take that step's time for zero (a caller's clock read before the
    step once made the first line say "ETA 451h19m")."""

    def __init__(self, phase: str, budget_s: float, work_unit: str = "images", interval_s: float = 15.0,
                 stream: Optional[TextIO] = None):
        if not budget_s > 0:
            raise ValueError(f"a time budget must be positive, got {budget_s} s")
        super().__init__(interval_s, stream, last_print=None)
        self.phase, self.budget_s, self.work_unit = phase, float(budget_s), work_unit
        self.start = time.monotonic()

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def line(self, work_done: float, extra: str = "", elapsed: Optional[float] = None) -> str:
        elapsed = self.elapsed() if elapsed is None else elapsed
        used = min(elapsed, self.budget_s)
        parts = [f"[{self.phase}]", f"{format_duration(used)} of {format_duration(self.budget_s)} "
                                    f"({100.0 * used / self.budget_s:.0f}%)",
                 f"ETA {format_duration(self.budget_s - used)}", f"{work_done:.0f} {self.work_unit}"]
        if elapsed > 0:
            parts.append(f"{work_done / elapsed:.1f} {self.work_unit}/s")
        if extra:
            parts.append(extra)
        return "  ".join(parts)

    def update(self, work_done: float, extra: str = "", force: bool = False) -> None:
        now = time.monotonic()
        self._print(now, force, lambda: self.line(work_done, extra, elapsed=now - self.start))
