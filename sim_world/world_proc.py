"""The world process: physics, radio and recording for agents that live elsewhere.

Lockstep (``clock = "lockstep"``), per tick k:
  1. apply liveliness changes: a vanished token fails the UAV (DESIGN.md failure
     semantics); a token that comes back makes the UAV eligible to rejoin;
  2. send every live UAV a ``TickMsg`` with its pose and the beacons delivered at k;
  3. wait until every *responsive* live agent has answered for k or ``deadline_s`` passes;
     an agent that misses is marked unresponsive (its last command is held, misses are
     counted, the world stops waiting for it) and rejoins when it answers a tick again;
  4. ``WorldSim.end_tick``: metrics, recording, radio routing, kinematics.

Realtime (``clock = "realtime"``): tick k starts at wall time k·T/speed; the world
sends the pose, waits for the tick's period collecting commands, and uses the last
command each agent sent, whatever tick it answered. Radio beacons go out on the
agents' radio keys by real timers (``loop.call_later``) after their sampled latency.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from antiflock_agents.beacon import Beacon
from antiflock_agents.bus import BoundedQueue, LivelinessChange, Received, TelemetryPublisher, ZenohBus
from antiflock_agents.coverage import decode_delta
from antiflock_agents.errors import ProtocolError
from antiflock_agents.keys import RunKeys
from antiflock_agents.wire import (
    JSON,
    MSGPACK,
    RadioMsg,
    StatusMsg,
    SupervisorRequest,
    TickMsg,
    decode_command,
    decode_report,
    decode_supervisor_reply,
    encode,
)

from .events import PROCESS_KINDS, Event
from .metrics import TickMetrics
from .mission import MissionSpec
from .world import Answer, WorldSim

__all__ = ["WorldConfig", "run_world"]

log = logging.getLogger("antiflock.world")


@dataclass(frozen=True, slots=True)
class WorldConfig:
    run_id: str
    out: Path
    clock: str = "lockstep"
    speed: float = 1.0
    wait_agents_s: float = 60.0
    report_grace_s: float = 3.0
    telemetry_every: int = 5
    owner_pid: int | None = None  # the launcher that started this world, if one did


@dataclass(slots=True)
class _AgentState:
    token: bool = False  # liveliness token present
    responsive: bool = True
    misses: int = 0
    late: int = 0
    last_answer_tick: int = -1
    rejoin_pending: bool = False
    generation: int = 0  # liveliness tokens seen (a restarted process brings a new one)
    thawed: bool = False  # just thawed on purpose: wait for its answer (lockstep stays exact)
    answer_ms: list[float] = field(default_factory=list)  # lockstep: tick sent → command received


@dataclass(slots=True)
class _Counters:
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if n == 1 or n % 100 == 0:
            log.warning("dropped a malformed message (%s), %d so far", reason, n)


class _World:
    def __init__(self, spec: MissionSpec, cfg: WorldConfig, bus: ZenohBus) -> None:
        self.spec, self.cfg, self.bus = spec, cfg, bus
        self.keys = RunKeys(cfg.run_id)
        self.sim = WorldSim(spec, cfg.out, "zenoh")
        self.sim.on_event = self._publish_event
        self.inq: BoundedQueue[Received | LivelinessChange] = BoundedQueue(65536)
        self.reports: BoundedQueue[Received] = BoundedQueue(4096)
        self.agents = {i: _AgentState() for i in range(spec.max_uavs)}
        self.replies: BoundedQueue[Received] = BoundedQueue(1024)
        self.supervisors: set[str] = set()  # hosts whose supervisor is present
        self.expect_gone: dict[int, str] = {}  # uav → reason, for injected kills and restarts
        self._req = 0
        self._pubs: dict[tuple[str, int], zenoh.Publisher] = {}
        self._tick_sent_at: float | None = None
        self.agent_telemetry: dict[int, dict[str, Any]] = {}
        self.counters = _Counters()
        self.stop = asyncio.Event()
        self.wait_s = 0.0  # wall time spent waiting for agents (lockstep)

    def declare(self) -> None:
        k = self.keys
        self.bus.subscribe(k.all_commands, self.inq)  # type: ignore[arg-type]
        self.bus.watch_liveliness(k.all_agents_alive, self.inq)  # type: ignore[arg-type]
        self.bus.watch_liveliness(k.all_supervisors_alive, self.inq)  # type: ignore[arg-type]
        self.bus.subscribe(k.all_reports, self.reports)
        self.bus.subscribe(k.supervisor_reply, self.replies)
        self.bus.subscribe(k.all_agent_telemetry, self.inq)  # type: ignore[arg-type]
        self.status_pub = self.bus.publisher(k.world_status, MSGPACK)
        self.sup_pub = self.bus.publisher(k.supervisor_request, MSGPACK)
        self.swarm_pub = self.bus.telemetry_publisher(k.telemetry_swarm)
        self.event_pub = self.bus.publisher(k.telemetry_events, JSON, block=False)
        self.coverage_pub = self.bus.telemetry_publisher(k.telemetry_coverage)
        self.scenario_pub = self.bus.telemetry_publisher(k.telemetry_scenario)
        self._uav_pubs: dict[int, TelemetryPublisher] = {}
        self._scenario_json = json.dumps(self.spec.to_dict() | {"run_id": self.cfg.run_id}).encode()
        self.bus.serve(k.world_scenario, self._scenario_json, JSON)  # agents without a scenario file ask
        for i in range(self.spec.uavs):
            self._pub("tick", i)
        self.bus.token(k.world_alive)

    def _pub(self, kind: str, i: int) -> zenoh.Publisher:
        """Per-UAV publishers, declared on first use (spawned UAVs get theirs late)."""
        pub = self._pubs.get((kind, i))
        if pub is None:
            key = {"tick": self.keys.tick, "radio": self.keys.radio}[kind](i)
            pub = self._pubs[(kind, i)] = self.bus.publisher(key, MSGPACK)
        return pub

    def _uav_pub(self, i: int) -> TelemetryPublisher:
        pub = self._uav_pubs.get(i)
        if pub is None:
            pub = self._uav_pubs[i] = self.bus.telemetry_publisher(self.keys.telemetry_uav(i))
        return pub

    # -- inbound -----------------------------------------------------------------------

    def _publish_event(self, rec: dict[str, Any]) -> None:
        self.event_pub.put(json.dumps(rec).encode())

    def _on_liveliness(self, k: int, ch: LivelinessChange) -> None:
        if ch.key.startswith(self.keys.base + "/alive/supervisor/"):
            host = ch.key.rsplit("/", 1)[1]
            (self.supervisors.add if ch.alive else self.supervisors.discard)(host)
            return
        uav = RunKeys.uav_of(ch.key, "alive")
        if uav is None or uav not in self.agents:
            self.counters.reject(f"liveliness: unknown key {ch.key[:80]}")
            return
        st = self.agents[uav]
        st.token = ch.alive
        if ch.alive:
            st.generation += 1
            if uav < self.sim.x.size and self.sim.failed[uav] and uav not in self.expect_gone:
                st.rejoin_pending = True
                self.sim.event(k, "agent_returned", uav=uav)
            return
        if uav in self.expect_gone:
            if self.expect_gone[uav] == "killed":
                del self.expect_gone[uav]
                self.sim.fail(k, uav, "killed", last_answer_tick=st.last_answer_tick)
            return  # a restart: the new process is on its way
        if uav in self.sim.frozen:
            self.sim.event(k, "lost_contact_while_frozen", uav=uav)
            return
        if uav < self.sim.x.size:
            self.sim.fail(k, uav, "liveliness lost", last_answer_tick=st.last_answer_tick)

    def _on_command(self, k: int, r: Received, answers: dict[int, Answer]) -> int | None:
        """Handle one command; returns the UAV id if it answered tick ``k``."""
        uav = RunKeys.uav_of(r.key, "command")
        if uav is None or uav not in self.agents:
            self.counters.reject(f"command on unknown key {r.key[:80]}")
            return None
        try:
            msg = decode_command(r.payload, uav)
        except ProtocolError as exc:
            self.counters.reject(f"command: {exc}")
            return None
        if uav >= self.sim.x.size:
            self.counters.reject(f"command from UAV {uav}, which does not fly (yet)")
            return None
        st = self.agents[uav]
        if self.cfg.clock == "lockstep" and msg.tick != k:
            st.late += 1
            return None
        if self.sim.failed[uav] and not st.rejoin_pending:
            return None
        st.last_answer_tick = msg.tick
        if self._tick_sent_at is not None and len(st.answer_ms) < 100_000:
            st.answer_ms.append(1000.0 * (time.perf_counter() - self._tick_sent_at))
        answers[uav] = Answer(msg.w, msg.target_x, msg.target_y, msg.beacon, msg.known)
        return uav

    def _on_agent_telemetry(self, r: Received) -> None:
        uav = RunKeys.uav_of(r.key, "telemetry")
        try:
            data = json.loads(r.payload)
            if uav is None or not isinstance(data, dict) or data.get("uav") != uav:
                raise ValueError("not this agent's telemetry")
        except ValueError as exc:
            self.counters.reject(f"agent telemetry: {exc}")
            return
        self.agent_telemetry[uav] = data

    def _dispatch(self, k: int, item: Received | LivelinessChange, answers: dict[int, Answer]) -> int | None:
        if isinstance(item, LivelinessChange):
            self._on_liveliness(k, item)
            return None
        if "/telemetry/" in item.key:
            self._on_agent_telemetry(item)
            return None
        return self._on_command(k, item, answers)

    def _drain(self, k: int, answers: dict[int, Answer]) -> None:
        while not self.inq.empty():
            self._dispatch(k, self.inq.get_nowait(), answers)

    # -- outbound ----------------------------------------------------------------------

    def _recipients(self) -> list[int]:
        sim = self.sim
        return [i for i in range(sim.x.size)
                if (sim.alive[i] and not sim.failed[i] and i not in sim.frozen) or self.agents[i].rejoin_pending]

    def _send_ticks(self, k: int, deliveries: dict[int, list[Beacon]]) -> list[int]:
        rec = self._recipients()
        for i in rec:
            pose = self.sim.pose(i)
            self._pub("tick", i).put(encode(TickMsg(i, k, pose.x, pose.y, pose.phi, tuple(deliveries.get(i, ())))))
        return rec

    # -- failure injection -------------------------------------------------------------

    async def _until(self, k: int, done: Callable[[], bool], timeout: float) -> bool:
        """Handle incoming traffic until ``done()`` holds; False on timeout."""
        scratch: dict[int, Answer] = {}
        self._drain(k, scratch)
        if done():
            return True
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                while not done():
                    self._dispatch(k, await self.inq.get(), scratch)
        return done()

    async def _ask(self, action: str, uav: int, timeout: float = 30.0) -> None:
        self._req += 1
        req = self._req
        self.sup_pub.put(encode(SupervisorRequest(req, action, uav)))
        try:
            async with asyncio.timeout(timeout):
                while True:
                    r = await self.replies.get()
                    try:
                        rep = decode_supervisor_reply(r.payload)
                    except ProtocolError as exc:
                        self.counters.reject(f"supervisor reply: {exc}")
                        continue
                    if rep.req == req:
                        break
        except TimeoutError:
            raise RuntimeError(f"no supervisor answered '{action} {uav}' within {timeout:g} s") from None
        if not rep.ok:
            log.warning("supervisor: %s", rep.detail)

    async def _inject(self, k: int, ev: Event) -> None:
        """Carry out a process event at tick k, before tick k is sent (so it is exact)."""
        sim, i = self.sim, ev.uav
        assert i is not None
        st = self.agents[i]
        if ev.kind == "kill":
            self.expect_gone[i] = "killed"
            await self._ask("kill", i)
            if not await self._until(k, lambda: bool(sim.failed[i]), 15.0):
                self.expect_gone.pop(i, None)
                sim.fail(k, i, "killed (liveliness token still present)")
        elif ev.kind == "freeze":
            await self._ask("freeze", i)
            sim.freeze(k, i)
        elif ev.kind == "thaw":
            await self._ask("thaw", i)
            sim.thaw(k, i)
            st.thawed = True
            if not st.token:  # the lease expired while it was frozen: wait for it to reconnect
                await self._until(k, lambda: st.token, 15.0)
        elif ev.kind in ("restart", "spawn"):
            gen = st.generation
            self.expect_gone[i] = "restart"
            await self._ask(ev.kind, i)
            ok = await self._until(k, lambda: st.generation > gen and st.token, 60.0)
            self.expect_gone.pop(i, None)
            if not ok:
                raise RuntimeError(f"agent {i} did not come up within 60 s after {ev.kind}")
            st.responsive, st.rejoin_pending = True, False
            if ev.kind == "spawn":
                sim.add_uav(k, ev)
            else:
                sim.restarted(k, i)

    def _telemetry(self, k: int, m: TickMetrics) -> None:
        """Telemetry of tick ``k`` (its poses and commands, as recorded), for whoever listens."""
        sim = self.sim
        every = k % self.cfg.telemetry_every == 0
        uav_wanted = every and any(self._uav_pub(i).wanted for i in range(sim.x.size))
        if not (self.swarm_pub.wanted or uav_wanted or (every and (self.coverage_pub.wanted
                                                                   or self.scenario_pub.wanted))):
            return
        pose, w = sim.trajectory[-1], sim.commands[-1]
        n = pose.shape[0]
        status = ["failed" if sim.failed[i] else ("active" if self.agents[i].responsive else "unresponsive")
                  for i in range(n)]
        uavs = [{"id": i, "x": round(float(pose[i, 0]), 3), "y": round(float(pose[i, 1]), 3),
                 "phi": round(float(pose[i, 2]), 5), "w": round(float(w[i]), 5), "status": status[i]}
                for i in range(n)]
        if self.swarm_pub.wanted:
            r = sim.radio
            self.swarm_pub.put(json.dumps({
                "tick": k, "t": round(m.t, 6), "coverage": m.coverage, "instantaneous": m.instantaneous,
                "alive": m.alive, "uavs": uavs,
                "radio": {"sent": r.sent, "delivered": r.delivered, "dropped": r.dropped},
            }).encode())
        if not every:
            return
        if self.coverage_pub.wanted:
            g = sim.grid
            self.coverage_pub.put(json.dumps({
                "tick": k, "nx": g.nx, "ny": g.ny,
                "covered": base64.b64encode(np.packbits(sim.truth.covered).tobytes()).decode()}).encode())
        if self.scenario_pub.wanted and k % (5 * self.cfg.telemetry_every) == 0:
            self.scenario_pub.put(self._scenario_json)  # late joiners learn the scenario within 5 s simulated
        for i, u in enumerate(uavs):
            pub = self._uav_pub(i)
            if pub.wanted:
                tel = self.agent_telemetry.get(i, {})
                pub.put(json.dumps(u | {"tick": k, "misses": self.agents[i].misses,
                                        "neighbours": tel.get("neighbours"), "known": tel.get("known")}).encode())

    # -- phases --------------------------------------------------------------------------

    async def wait_for_agents(self) -> None:
        answers: dict[int, Answer] = {}
        need_sup = any(ev.kind in PROCESS_KINDS for ev in self.spec.events)
        try:
            async with asyncio.timeout(self.cfg.wait_agents_s):
                while not (all(self.agents[i].token for i in range(self.spec.uavs))
                           and (self.supervisors or not need_sup)):
                    self._dispatch(0, await self.inq.get(), answers)
        except TimeoutError:
            missing = [i for i in range(self.spec.uavs) if not self.agents[i].token]
            what = f"agents {missing}" if missing else "a supervisor (the scenario injects process events)"
            raise RuntimeError(f"{what} did not appear within {self.cfg.wait_agents_s:g} s") from None
        self.status_pub.put(encode(StatusMsg("ready", 0, "all agents present")))
        self.sim.start = time.perf_counter()  # wall_s counts the mission, not the start-up
        log.info("all %d agents present; starting %s run %s", self.spec.uavs, self.cfg.clock, self.cfg.run_id)

    async def lockstep(self) -> str:
        sim, spec = self.sim, self.spec
        last: tuple[int, TickMetrics] | None = None
        for k in range(spec.max_ticks + 1):
            if self.stop.is_set():
                return "interrupted"
            events = sim.due_events(k)
            if events:  # injecting can take a while (a supervisor's answer): write first
                sim.write_tick()
            for ev in events:
                await self._inject(k, ev)
            answers: dict[int, Answer] = {}
            self._drain(k, answers)
            answers.clear()  # nothing can answer k before k is sent
            rec = self._send_ticks(k, sim.deliver(k))
            t0 = self._tick_sent_at = time.perf_counter()
            # while the agents think: the recording of tick k − 1, ground truth of tick k,
            # telemetry of tick k − 1
            sim.write_tick()
            sim.measure(k)
            if last is not None:
                self._telemetry(*last)
                last = None
            waiting = {i for i in rec if self.agents[i].responsive or self.agents[i].thawed}
            # one timer per tick, not per message: the wait is the hot path of lockstep
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(spec.deadline_s):
                    while waiting:
                        uav = self._dispatch(k, await self.inq.get(), answers)
                        waiting.discard(uav)
                        if sim.failed.any():
                            waiting = {i for i in waiting if not sim.failed[i] or self.agents[i].rejoin_pending}
            self._drain(k, answers)
            self.wait_s += time.perf_counter() - t0
            self._account(k, rec, answers)
            m, end = sim.end_tick(k, answers, write_later=True)
            last = (k, m)
            if end:
                self._telemetry(*last)
                return self._ending(end)
        return "duration"

    def _ending(self, reason: str) -> str:
        """When the launcher dies, all its children get SIGTERM at once and the agents' exits
        may reach the world before its own signal: that run was interrupted, not emptied."""
        owner_gone = self.cfg.owner_pid is not None and os.getppid() != self.cfg.owner_pid
        return "interrupted" if reason == "no_uav_left" and (self.stop.is_set() or owner_gone) else reason

    def _account(self, k: int, recipients: list[int], answers: dict[int, Answer]) -> None:
        for i in self.sim.frozen:  # frozen on purpose: not waited for, but its misses count
            st = self.agents[i]
            st.misses += 1
            if st.responsive:
                st.responsive = False
                self.sim.event(k, "deadline_missed", uav=i)
        for i in recipients:
            st = self.agents[i]
            st.thawed = False
            if i in answers:
                if st.rejoin_pending:
                    st.rejoin_pending = False
                    self.sim.rejoin(k, i)
                if not st.responsive:
                    st.responsive = True
                    self.sim.event(k, "agent_rejoined", uav=i, misses=st.misses)
            elif not self.sim.failed[i]:
                st.misses += 1
                if st.responsive:
                    st.responsive = False
                    self.sim.event(k, "deadline_missed", uav=i)

    async def realtime(self) -> str:
        sim, spec, loop = self.sim, self.spec, asyncio.get_running_loop()
        period = spec.params.T / self.cfg.speed
        sim.radio.realtime = True

        def route(j: int, b: Beacon, delay_s: float) -> None:
            payload = encode(RadioMsg(j, b))
            loop.call_later(delay_s / self.cfg.speed, self._pub("radio", j).put, payload)

        sim.on_route = route
        t_start = loop.time()
        jitter: list[float] = []
        latest: dict[int, Answer] = {}
        for k in range(spec.max_ticks + 1):
            if self.stop.is_set():
                return "interrupted"
            due = t_start + k * period
            await asyncio.sleep(max(0.0, due - loop.time()))
            jitter.append((loop.time() - due) * 1000.0)
            for ev in sim.due_events(k):
                await self._inject(k, ev)
            sim.deliver(k)  # nothing is queued in realtime: beacons go out by timers
            rec = self._send_ticks(k, {})
            fresh: dict[int, Answer] = {}
            while loop.time() < due + period:
                try:
                    async with asyncio.timeout(max(0.0, due + period - loop.time())):
                        item = await self.inq.get()
                except TimeoutError:
                    break
                self._dispatch(k, item, fresh)
            self._drain(k, fresh)
            latest.update({i: a for i, a in fresh.items()})
            self._account(k, rec, fresh)
            # the last command of each agent holds; a beacon is sent once
            answers = {i: (fresh[i] if i in fresh else Answer(a.w, a.target_x, a.target_y, None))
                       for i, a in latest.items()}
            m, end = sim.end_tick(k, answers)
            self._telemetry(k, m)
            if end:
                sim.extra["tick_jitter_ms_p50"] = round(float(np.percentile(jitter, 50)), 3)
                sim.extra["tick_jitter_ms_p99"] = round(float(np.percentile(jitter, 99)), 3)
                return self._ending(end)
        return "duration"

    async def collect_reports(self, reason: str) -> dict[int, np.ndarray]:
        self.status_pub.put(encode(StatusMsg("ended", max(self.sim.ticks - 1, 0), reason)))
        maps: dict[int, np.ndarray] = {}
        expect = {i for i, s in self.agents.items() if s.token and i not in self.sim.frozen}
        g = self.sim.grid
        try:
            async with asyncio.timeout(self.cfg.report_grace_s):
                while not expect <= maps.keys():
                    r = await self.reports.get()
                    uav = RunKeys.uav_of(r.key, "report")
                    try:
                        rep = decode_report(r.payload, uav)
                        d = decode_delta(rep.map, g.nx, g.ny)
                    except ProtocolError as exc:
                        self.counters.reject(f"report: {exc}")
                        continue
                    full = np.zeros(g.size, dtype=np.uint32)
                    full[d.indices] = d.stamps
                    maps[rep.uav] = full
        except TimeoutError:
            log.warning("no final map from agents %s", sorted(expect - maps.keys()))
        return maps

    def extra(self) -> dict[str, Any]:
        return {
            "clock": self.cfg.clock,
            "deadline_misses": {str(i): s.misses for i, s in self.agents.items()},
            "late_commands": sum(s.late for s in self.agents.values()),
            "messages_rejected": sum(self.counters.rejected.values()),
            "rejected_reasons": self.counters.rejected,
            "world_wait_s": round(self.wait_s, 3),
            "answer_ms_p50": {str(i): round(float(np.percentile(s.answer_ms, 50)), 3)
                              for i, s in self.agents.items() if s.answer_ms},
            "agents": {str(i): t for i, t in sorted(self.agent_telemetry.items())},
        }


async def run_world(spec: MissionSpec, cfg: WorldConfig, zconf: zenoh.Config) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    bus = ZenohBus(zconf)
    world: _World | None = None
    reason = "interrupted"
    try:
        world = _World(spec, cfg, bus)
        w = world
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, w.stop.set)
        w.declare()
        await w.wait_for_agents()
        reason = await (w.lockstep() if cfg.clock == "lockstep" else w.realtime())
        maps = await w.collect_reports(reason)
        w.sim.extra.update(w.extra())
        return w.sim.finish(reason, maps)
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        if world is not None and not world.sim.finished:
            world.sim.extra.update(world.extra())
            world.sim.finish(reason)
        bus.close()
