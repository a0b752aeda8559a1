"""Progress on a terminal for one run: one self-overwriting line, or a line every 10 %."""

from __future__ import annotations

import sys
import time
from typing import TextIO

from sim_world.metrics import TickMetrics

__all__ = ["Progress"]


class Progress:
    """One self-overwriting line on a terminal; a line every 10% otherwise."""

    def __init__(self, stream: TextIO = sys.stderr, target: float = 0.99) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0
        self.next_mark = 0.1
        self.target = target

    def __call__(self, m: TickMetrics) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self.last >= 0.2:
                self.last = now
                self.stream.write(f"\r  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%  inst={100 * m.instantaneous:5.1f}%"
                                  f"  alive={m.alive}  ")
                self.stream.flush()
        elif m.coverage >= self.next_mark:
            self.stream.write(f"  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%\n")
            self.next_mark = min(self.next_mark + 0.1, self.target)
            if m.coverage >= self.target:
                self.next_mark = 2.0

    def simple(self, t: float, coverage: float) -> None:
        self.stream.write(f"\r  t={t:7.1f} s  AC={100 * coverage:6.2f}%  " if self.tty else "")
        if not self.tty and coverage >= self.next_mark:
            self.stream.write(f"  t={t:7.1f} s  AC={100 * coverage:6.2f}%\n")
            self.next_mark = min(self.next_mark + 0.1, self.target) if coverage < self.target else 2.0
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
