"""An embedded Zenoh router: a Python session opened in router mode."""

from __future__ import annotations

import signal
import sys
import threading

import zenoh

from antiflock_agents.bus import open_session

__all__ = ["serve"]

READY = "READY"


def serve(conf: zenoh.Config, listen: list[str]) -> int:
    """Run until SIGTERM/SIGINT. Prints ``READY <endpoints>`` on stdout once listening."""
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    session = open_session(conf)
    try:
        print(f"{READY} {' '.join(listen)}", flush=True)
        print(f"antiflock router {session.info.zid()} listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        done.wait()
    finally:
        session.close()
    return 0
