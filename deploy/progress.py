"""Progress on stderr, drawn by tqdm: a bar of runs for an experiment, a coverage bar for one run.

On a terminal the bar redraws itself in place. Anywhere else (a pipe, a log file, CI) it
prints a plain line when it starts, at most one every ``interval`` seconds while it moves,
and one when it ends, so that logs are not flooded.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

from tqdm import tqdm

from sim_world.metrics import TickMetrics

__all__ = ["Progress", "bar", "note"]


class _Lines:
    """A stream that is not a terminal, as tqdm's output: each redraw becomes one plain line
    (tqdm redraws with a carriage return and pads with spaces)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream

    def write(self, s: str) -> int:
        text = s.replace("\r", "").strip()
        if text:
            self.stream.write(text + "\n")
        return len(s)

    def flush(self) -> None:
        self.stream.flush()


def bar(total: float, desc: str, *, initial: float = 0, unit: str = "run", stream: TextIO | None = None,
        interval: float = 30.0, **kw: Any) -> tqdm:
    """A tqdm bar on ``stream`` (stderr): in place on a terminal, else a line per ``interval`` s."""
    stream = stream if stream is not None else sys.stderr
    tty = stream.isatty()
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream if tty else _Lines(stream),
                mininterval=0.2 if tty else interval, dynamic_ncols=tty, ascii=not tty, leave=True, **kw)


def note(b: tqdm | None, text: str, stream: TextIO | None = None) -> None:
    """A line of text above the bar (or alone, without one)."""
    stream = stream if stream is not None else sys.stderr
    if b is None:
        stream.write(text + "\n")
        stream.flush()
    else:
        b.write(text, file=stream)


class Progress:
    """One run's cumulative coverage against its target, with the simulated time (and the
    instantaneous coverage and live UAVs, in the single-process engine). The bar is made at
    the first tick, so a run that shows no progress prints nothing."""

    def __init__(self, stream: TextIO = sys.stderr, target: float = 0.99) -> None:
        self.stream = stream
        self.target = target
        self.bar: tqdm | None = None

    def _show(self, coverage: float, postfix: str) -> None:
        total = round(100 * self.target, 2)
        if self.bar is None:  # its first line shows the first tick
            self.bar = bar(total, "  AC", initial=min(100 * coverage, total), unit="%", stream=self.stream,
                           interval=10.0, postfix=postfix,
                           bar_format="{desc} {n:6.2f} % of {total:g} %{postfix}  |{bar:20}|")
            return
        self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.update(min(100 * coverage, total) - self.bar.n)

    def __call__(self, m: TickMetrics) -> None:
        self._show(m.coverage, f"t={m.t:7.1f} s, inst={100 * m.instantaneous:5.1f} %, alive={m.alive}")

    def simple(self, t: float, coverage: float) -> None:
        self._show(coverage, f"t={t:7.1f} s")

    def done(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
