"""The supervisor: carries out the world's process events on this machine's agents.

The world publishes a ``SupervisorRequest`` (kill, freeze, thaw, restart, spawn) on
``antiflock/<run>/supervisor/request`` at the exact tick an event fires and waits for the
``SupervisorReply``; the supervisor acts on the process (SIGKILL, SIGSTOP, SIGCONT, a fresh
process with the same id and an empty map, a new process) and answers. It holds the
liveliness token ``alive/supervisor`` so the world knows it can inject failures.

It is synchronous on purpose: the launcher's main loop calls :meth:`serve` between its
checks of the children; the Zenoh callback only hands requests to a ``queue.SimpleQueue``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
from collections.abc import Callable, Sequence

import zenoh

from antiflock_agents.bus import open_session
from antiflock_agents.errors import ProtocolError
from antiflock_agents.keys import RunKeys
from antiflock_agents.wire import MSGPACK, SupervisorReply, decode_supervisor_request, encode

from .procs import Child, ProcessGroup

__all__ = ["Supervisor"]

log = logging.getLogger("antiflock.supervisor")


class Supervisor:
    def __init__(self, pg: ProcessGroup, run_id: str, conf: zenoh.Config,
                 agent_argv: Callable[[int], Sequence[str]], uavs: Sequence[int] | None = None,
                 agent_env: dict[str, str] | None = None, host: str = "local", spawns: bool = True) -> None:
        self.pg = pg
        self.keys = RunKeys(run_id)
        self.agent_argv = agent_argv
        self.agent_env = agent_env
        self.local = set(uavs) if uavs is not None else None  # None: every UAV is ours
        self.spawns = spawns  # this host starts the UAVs of "spawn" events
        self.host = host
        self.requests: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.session = open_session(conf)
        self._sub = self.session.declare_subscriber(
            self.keys.supervisor_request, lambda s: self.requests.put(s.payload.to_bytes()))
        self._token = self.session.liveliness().declare_token(self.keys.supervisor_alive(host))
        self.actions: list[tuple[str, int]] = []

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
            self._token.undeclare()
        self.session.close()

    def agent(self, uav: int) -> Child | None:
        return self.pg.get(f"agent-{uav}")

    def start_agent(self, uav: int) -> Child:
        return self.pg.start(f"agent-{uav}", self.agent_argv(uav), env=self.agent_env)

    def serve(self, timeout: float) -> None:
        """Handle the requests that arrive within ``timeout`` seconds (at least the first)."""
        try:
            data = self.requests.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            self._handle(data)
            try:
                data = self.requests.get_nowait()
            except queue.Empty:
                return

    def _handle(self, data: bytes) -> None:
        try:
            req = decode_supervisor_request(data)
        except ProtocolError as exc:
            log.warning("dropped a malformed supervisor request: %s", exc)
            return
        if req.action == "spawn":
            if not self.spawns:
                return  # another host starts new UAVs
            if self.local is not None:
                self.local.add(req.uav)
        elif self.local is not None and req.uav not in self.local:
            return  # another host's agent
        ok, detail = True, ""
        child = self.agent(req.uav)
        try:
            if req.action == "kill":
                ok = self._signal(child, signal.SIGKILL)
                if ok and child is not None:
                    child.popen.wait()
            elif req.action == "freeze":
                ok = self._signal(child, signal.SIGSTOP)
            elif req.action == "thaw":
                ok = self._signal(child, signal.SIGCONT)
            elif req.action in ("restart", "spawn"):
                if child is not None and child.alive():
                    self._signal(child, signal.SIGKILL)
                    child.popen.wait()
                self.start_agent(req.uav)
            detail = f"{req.action} agent {req.uav}: {'done' if ok else 'no such live process'}"
        except OSError as exc:
            ok, detail = False, f"{req.action} agent {req.uav}: {exc}"
        self.actions.append((req.action, req.uav))
        log.info(detail)
        self.session.put(self.keys.supervisor_reply, encode(SupervisorReply(req.req, ok, detail)),
                         encoding=zenoh.Encoding(MSGPACK))

    @staticmethod
    def _signal(child: Child | None, sig: int) -> bool:
        if child is None or not child.alive():
            return False
        with contextlib.suppress(ProcessLookupError):
            child.popen.send_signal(sig)
            return True
        return False
