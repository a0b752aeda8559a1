"""An embedded Zenoh router: a Python session opened in router mode."""

from __future__ import annotations

import signal
import sys

import zenoh

from antiflock_agents.bus import open_session

__all__ = ["serve"]

READY = "READY"
STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT, signal.SIGHUP}


def serve(conf: zenoh.Config, listen: list[str]) -> int:
    """Run until SIGTERM/SIGINT/SIGHUP. Prints ``READY <endpoints>`` on stdout once listening.

    The stop signals are blocked before Zenoh starts its threads (which inherit the mask)
    and then awaited synchronously: a signal the kernel would otherwise hand to a Zenoh
    thread cannot be lost while the main thread sleeps (a parent-death SIGTERM was)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # kept blocked: the process ends here
    session = open_session(conf)
    try:
        print(f"{READY} {' '.join(listen)}", flush=True)
        print(f"antiflock router {session.info.zid()} listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        sig = signal.sigwait(STOP_SIGNALS)
        print(f"antiflock router: stopping ({signal.Signals(sig).name})", file=sys.stderr, flush=True)
    finally:
        session.close()
    return 0
