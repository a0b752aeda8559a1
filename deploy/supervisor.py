"""The supervisor: carries out the world's process events on this machine's agents.

The world publishes a ``SupervisorRequest`` (kill, freeze, thaw, restart, spawn) on
``antiflock/<run>/supervisor/request`` at the exact tick an event fires and waits for the
``SupervisorReply``; the supervisor acts on the process (SIGKILL, SIGSTOP, SIGCONT, a fresh
process with the same id and an empty map, a new process) and answers. It holds the
liveliness token ``alive/supervisor/<host>/<zid>`` so the world knows it can inject
failures, and refuses to start when another live supervisor has the same host name.

A request is carried out only if it can be this run's: it names the Zenoh id of the world
of the run (the first world token the supervisor saw), and the scenario event it cites
(its index in the timeline) has the same action and UAV and has not been carried out
before. Anything else is counted and ignored; a request for an event already carried out
is answered with a refusal, so that the world records the incident.

It is synchronous on purpose: the launcher's main loop calls :meth:`serve` between its
checks of the children; the Zenoh callbacks only hand requests to a bounded ``queue.Queue``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
from collections.abc import Callable, Sequence

import zenoh

from antiflock_agents.bus import open_session
from antiflock_agents.errors import ClaimError, ProtocolError
from antiflock_agents.keys import RunKeys
from antiflock_agents.mission import Event
from antiflock_agents.rejections import Rejections
from antiflock_agents.wire import MSGPACK, SupervisorReply, decode_supervisor_request, encode

from .procs import Child, ProcessGroup

__all__ = ["Supervisor", "resume_options"]

log = logging.getLogger("antiflock.supervisor")


def resume_options(uavs: Sequence[int], tick: int | None) -> Callable[[int], list[str]]:
    """The extra options of a UAV's next agent process in a run resumed after ``tick``: the
    first process of each of ``uavs`` rebuilds its state (``--resume-at``); a later one (a
    scripted restart) starts empty, as restarts do. ``tick`` None: not a resumed run."""
    first = set(uavs) if tick is not None else set()

    def options(i: int) -> list[str]:
        if i not in first:
            return []
        first.discard(i)
        return ["--resume-at", str(tick)]

    return options


class Supervisor:
    def __init__(self, pg: ProcessGroup, run_id: str, conf: zenoh.Config,
                 agent_argv: Callable[[int], Sequence[str]], events: Sequence[Event],
                 uavs: Sequence[int] | None = None, host: str = "local", spawns: bool = True) -> None:
        self.pg = pg
        self.keys = RunKeys(run_id)
        self.agent_argv = agent_argv
        self.events = tuple(events)
        self.done: set[int] = set()  # indices of the scenario events carried out
        self.local = set(uavs) if uavs is not None else None  # None: every UAV is ours
        self.spawns = spawns  # this host starts the UAVs of "spawn" events
        self.host = host
        self.world: str | None = None  # the Zenoh id of the run's world, from its token
        self.rejected = Rejections(log, who="supervisor ")
        # bounded: a flood of requests is dropped (and counted) here, not queued without end
        self.inbox: queue.Queue[tuple[str, str, bytes | bool]] = queue.Queue(maxsize=4096)
        self.dropped = 0
        self.session = open_session(conf)
        self.zid = str(self.session.info.zid())
        self._decl: list[object] = []
        try:
            self._decl.append(self.session.declare_subscriber(
                self.keys.supervisor_request,
                lambda s: self._offer(("req", str(s.key_expr), s.payload.to_bytes()) if len(s.payload) <= 4096
                                      else ("big", "", b""))))
            self._decl.append(self.session.liveliness().declare_subscriber(
                self.keys.all_worlds_alive,
                lambda s: self._offer(("world", str(s.key_expr), s.kind != zenoh.SampleKind.DELETE)), history=True))
            own = self.keys.supervisor_alive(host, self.zid)
            self._decl.append(self.session.liveliness().declare_token(own))
            others = [str(r.ok.key_expr) for r in self.session.liveliness().get(
                self.keys.supervisor_alive_any(host), timeout=2.0) if r.ok is not None]
            others = [k for k in others if k != own]
            if others:
                raise ClaimError(f"host {host!r} of run {run_id} already has a live supervisor "
                                 f"({others[0].rsplit('/', 1)[1]}): refusing to start a second one")
        except BaseException:
            self.close()
            raise
        self.actions: list[tuple[str, int]] = []

    def _offer(self, item: tuple[str, str, bytes | bool]) -> None:  # on a Zenoh thread
        try:
            self.inbox.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        for d in reversed(self._decl):
            with contextlib.suppress(Exception):
                d.undeclare()  # type: ignore[attr-defined]
        self._decl.clear()
        with contextlib.suppress(Exception):
            self.session.close()

    def agent(self, uav: int) -> Child | None:
        return self.pg.get(f"agent-{uav}")

    def start_agent(self, uav: int, restarted: bool = False) -> Child:
        """Start UAV ``uav``'s agent process; ``restarted``: it replaces one that was killed
        (a scripted restart), and its policy is told so."""
        return self.pg.start(f"agent-{uav}", [*self.agent_argv(uav), *(["--restarted"] if restarted else [])])

    def serve(self, timeout: float) -> None:
        """Handle what arrives within ``timeout`` seconds (at least the first item)."""
        try:
            item = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            self._on(*item)
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                return

    def _on(self, kind: str, key: str, data: bytes | bool) -> None:
        if kind == "world":
            p = self.keys.parse(key)
            if p is not None and p.kind == "alive_world" and data is True and self.world is None:
                self.world = p.zid
                log.info("serving world %s of run %s", p.zid, self.keys.run)
            return
        if kind == "big":
            self.rejected.add("request: larger than any request")
            return
        assert isinstance(data, bytes)
        self._handle(data)

    def _check(self, data: bytes) -> tuple[int, str, int, int] | None:
        """The request's (req, action, uav, event index) if it can be this run's, else None."""
        try:
            req = decode_supervisor_request(data)
        except ProtocolError as exc:
            self.rejected.add(exc.reason, str(exc))
            return None
        if self.world is None or req.world != self.world:
            self.rejected.add("request: not from this run's world")
            return None
        if not req.event < len(self.events):
            self.rejected.add("request: names no event of the scenario")
            return None
        ev = self.events[req.event]
        if ev.kind != req.action or ev.uav != req.uav:
            self.rejected.add("request: differs from the scenario's event it names")
            return None
        return req.req, req.action, req.uav, req.event

    def _handle(self, data: bytes) -> None:
        checked = self._check(data)
        if checked is None:
            return
        rid, action, uav, event = checked
        if action == "spawn":
            if not self.spawns:
                return  # another host starts new UAVs
        elif self.local is not None and uav not in self.local:
            return  # another host's agent
        if event in self.done:
            self.rejected.add("request: for an event already carried out")
            self._reply(rid, False, f"{action} agent {uav}: event {event} was already carried out")
            return
        self.done.add(event)
        if action == "spawn" and self.local is not None:
            self.local.add(uav)
        ok, detail = True, ""
        child = self.agent(uav)
        try:
            if action == "kill":
                ok = self._signal(child, signal.SIGKILL)
                if ok and child is not None:
                    child.popen.wait()
            elif action == "freeze":
                ok = self._signal(child, signal.SIGSTOP)
            elif action == "thaw":
                ok = self._signal(child, signal.SIGCONT)
            elif action in ("restart", "spawn"):
                if child is not None and child.alive():
                    self._signal(child, signal.SIGKILL)
                    child.popen.wait()
                self.start_agent(uav, restarted=action == "restart")
            detail = f"{action} agent {uav}: {'done' if ok else 'no such live process'}"
        except OSError as exc:
            ok, detail = False, f"{action} agent {uav}: {exc}"
        self.actions.append((action, uav))
        log.info(detail)
        self._reply(rid, ok, detail)

    def _reply(self, rid: int, ok: bool, detail: str) -> None:
        self.session.put(self.keys.supervisor_reply, encode(SupervisorReply(rid, ok, detail[:500], self.host,
                                                                            self.zid)),
                         encoding=zenoh.Encoding(MSGPACK))

    @staticmethod
    def _signal(child: Child | None, sig: int) -> bool:
        if child is None or not child.alive():
            return False
        with contextlib.suppress(ProcessLookupError):
            child.popen.send_signal(sig)
            return True
        return False
