"""How an asyncio process learns it must stop: SIGTERM and SIGINT, seen by its tasks and by
a computation running in a thread (which cannot be cancelled and must ask)."""

from __future__ import annotations

import asyncio
import signal
import threading
from dataclasses import dataclass, field

__all__ = ["StopSignals", "install_stop_signals", "remove_stop_signals"]

SIGNALS = (signal.SIGTERM, signal.SIGINT)


@dataclass(slots=True)
class StopSignals:
    stop: asyncio.Event = field(default_factory=asyncio.Event)  # for the tasks: await stop.wait()
    halt: threading.Event = field(default_factory=threading.Event)  # for a thread: halt.is_set()

    def set(self) -> None:
        self.stop.set()
        self.halt.set()


def install_stop_signals(loop: asyncio.AbstractEventLoop) -> StopSignals:
    """SIGTERM and SIGINT set both events of the returned pair, until
    :func:`remove_stop_signals`."""
    s = StopSignals()
    for sig in SIGNALS:
        loop.add_signal_handler(sig, s.set)
    return s


def remove_stop_signals(loop: asyncio.AbstractEventLoop) -> None:
    for sig in SIGNALS:
        loop.remove_signal_handler(sig)
