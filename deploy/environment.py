"""The environment variables antiflock reads, read once at the command boundary.

:func:`deploy.cli.main` calls :meth:`Environment.read` before dispatching and passes what
it found down as parameters; nothing else reads ``os.environ`` for antiflock's own
switches. docs/deploy.md, "Environment", documents each variable.

| variable | read as | effect |
|---|---|---|
| ``ANTIFLOCK_LOOP`` | ``asyncio`` or empty | ``asyncio`` runs worlds and agents on asyncio's loop instead of uvloop |
| ``ZENOH_RUNTIME`` | Zenoh's own syntax | Zenoh's runtime threads; unset, each role gets its default (below) |
| ``ANTIFLOCK_PARENT_PID`` | a pid | set by a launcher for its children: follow that parent's death |
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = ["LOOP_ENV", "RUNTIME_ENV", "Environment", "run_async", "zenoh_runtime"]

T = TypeVar("T")

LOOP_ENV = "ANTIFLOCK_LOOP"
RUNTIME_ENV = "ZENOH_RUNTIME"

# Worlds, agents, hosts and monitors: every pool handed over to "app", one worker thread per
# process. Seven or more processes share two cores, and Zenoh's default five pools per
# process cost more in wake-ups than they buy (docs/benchmarks.md).
#
# The router keeps Zenoh's own pools (rx, tx, acc, net apart) with two app workers. With
# every pool handed over to one (measured here with 1, 2 and 4 workers alike), large junk
# payloads on a run's keys (100 KB to 1 MB, 5 to 50 a second) froze the router within
# seconds: every thread idle, nothing routed, every run on it stalled until leases expired.
# With its own pools it kept routing 20 MB/s of junk beside a lockstep run that stayed
# exact (tests/test_rogue.py floods it).
_POOLS = "rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app)"


def zenoh_runtime(command: str) -> str:
    """The default ``ZENOH_RUNTIME`` of a command's process."""
    if command == "router":
        return "(app: (worker_threads: 2))"
    return f"({_POOLS}, app: (worker_threads: 1))"


@dataclass(frozen=True, slots=True)
class Environment:
    loop: str = ""  # "asyncio": no uvloop
    zenoh_runtime: str | None = None  # the user's own ZENOH_RUNTIME, if set

    def for_children(self) -> dict[str, str]:
        """What children get of it: the user's own runtime choice, never this process's default."""
        return {RUNTIME_ENV: self.zenoh_runtime} if self.zenoh_runtime else {}

    @classmethod
    def read(cls, environ: Mapping[str, str]) -> Environment:
        return cls(loop=environ.get(LOOP_ENV, "").strip().lower(), zenoh_runtime=environ.get(RUNTIME_ENV) or None)


def run_async(main: Coroutine[Any, Any, T], *, fast_loop: bool = True, loop: str = "") -> T:
    """Run a world's or an agent's coroutine. With ``fast_loop``, on uvloop when it is
    installed (a libuv loop: less Python per wake-up, and every Zenoh sample costs one;
    about 8 % less CPU per distributed lockstep tick at N = 5, docs/benchmarks.md), else on
    asyncio's own loop; ``ANTIFLOCK_LOOP=asyncio`` (read once, by :func:`main`) picks
    asyncio's loop regardless (``loop`` overrides what was read). The realtime world asks
    for asyncio's loop: libuv's clock counts whole milliseconds and is read once per loop
    iteration, too coarse for radio delays and tick pacing."""
    factory: Callable[[], asyncio.AbstractEventLoop] | None = None
    if fast_loop and loop != "asyncio":
        try:
            import uvloop
        except ImportError:
            pass
        else:
            factory = uvloop.new_event_loop
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)
