"""The world process: physics, radio and recording for agents that live elsewhere.

Shape: a thin I/O shell around two pure pieces — :class:`~sim_world.world.WorldSim` (one
tick of the world) and :class:`~sim_world.roster.Roster` (the world's view of each agent
process, a state machine with a transition table). The shell is one ``asyncio.TaskGroup``:
the mission (waiting for agents, the clock loop, collecting reports), a telemetry reader,
a heartbeat (it notices when this process could not run: frozen, starved) and a stopper
that ends the group on SIGTERM/SIGINT, so that a signal reaches every wait, whatever the
phase. Inbound traffic comes on separate bounded queues: control (commands and
liveliness, in arrival order), agent telemetry, reports and supervisor replies, so that
control traffic never waits behind telemetry.

Every input is checked where it arrives (docs/protocol.md, Validation): the key must name a
UAV of this run, the payload must decode, the sender must be the process bound to that UAV
(its Zenoh id), a command must answer the tick asked and carry the pose the world sent. What
fails is counted by reason and ignored; what only a forger or a second sender could cause
(two different answers for one tick) is an *incident* that leaves the run incomplete. An
answer identical byte for byte to one already taken is nothing new (the agent answers a
resent tick again).

Faults of the infrastructure (docs/reliability.md): a world that lost its router, or that
was frozen past its lease, pauses and recovers (waits for the router up to
``router_grace_s``, asks the router who is there, resends the current tick byte for byte);
the lockstep world writes checkpoints (sim_world/checkpoint.py) and can resume from one.

Lockstep (``clock = "lockstep"``), per tick k:
  1. carry out the scenario's process events of tick k (the supervisors act, the world
     waits for the outcome on liveliness);
  2. send every recipient a ``TickMsg`` with its pose and the beacons delivered at k;
  3. wait until every waited-for agent has answered for k or ``deadline_s`` passes; an
     agent that misses is unresponsive (its last command is held) until it answers again;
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
import hashlib
import heapq
import itertools
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from antiflock_agents.beacon import Beacon
from antiflock_agents.bus import BoundedQueue, LivelinessChange, Received, TelemetryPublisher, ZenohBus
from antiflock_agents.core import AgentCore
from antiflock_agents.coverage import decode_delta, max_encoded_delta
from antiflock_agents.errors import ClaimError, ProtocolError
from antiflock_agents.keys import RunKeys
from antiflock_agents.mission import PROCESS_KINDS, Event, MissionSpec
from antiflock_agents.rejections import Rejections
from antiflock_agents.stopping import install_stop_signals, remove_stop_signals
from antiflock_agents.wire import (
    AGE_OVERFLOW,
    JSON,
    MAX_TELEMETRY,
    MSGPACK,
    RADIO_BATCH_BYTES,
    StatusMsg,
    SupervisorRequest,
    decode_agent_telemetry,
    decode_command,
    decode_report,
    decode_supervisor_reply,
    encode,
    encode_radio,
    encode_tick,
    pack_beacon,
)

from .checkpoint import Checkpoint, rebuild, state_digest, write_checkpoint
from .metrics import Recent, TickMetrics, neighbour_age_summary
from .recording import RunRecorder
from .roster import RECIPIENTS, Effect, Roster
from .world import Answer, WorldSim

__all__ = ["EXIT_INCOMPLETE", "WorldConfig", "run_world"]

log = logging.getLogger("antiflock.world")
EXIT_INCOMPLETE = 3  # the run ended, but not by its own end condition or not as its scenario says
STALL_S = 1.0  # this process not running for longer than this is a stall (SIGSTOP, starvation)
ANSWERS_KEPT = 10_000  # answer_ms_p50: the median of each agent's last this many answers
JITTER_KEPT = 100_000  # tick_jitter_ms_*: over the last this many ticks
# realtime: a tick's answers are taken until its period ends less the time the world needs
# for the next tick to start on time (RealtimeMargin)
RT_WORK_SHARE = 0.25
RT_WORK_SLACK_S = 0.002
RT_WORK_DECAY = 0.98  # a margin no tick needed shrinks by 2 % a tick
REANNOUNCE_S = 0.5  # while final reports are missing, "ended" is sent again this often
REPORT_CAP_S_PER_AGENT = 0.5  # the longest wait for final reports: report_grace_s + this per agent
AFTER_STALL_S = 5.0  # token losses reported this soon after a stall may be this world's own lost link
SUPERVISOR_GONE_S = 5.0  # no supervisor token for this long while one is asked: nobody is left to answer


class RealtimeMargin:
    """How long before a realtime period ends the world stops taking answers, so that the
    next tick starts on time (a sans-I/O piece: the loop feeds it what it measured).

    Two things fall between a close and the next tick: the world's own work (ending the
    tick: radio, kinematics, recording; and publishing radio messages, none with a latency
    of whole ticks, whose beacons go inside the ticks), measured; and whatever still made
    the tick start late (agents still busy hold the cores), seen as lateness. Each is the largest of the
    last ticks', forgotten by RT_WORK_DECAY a tick, and the margin is their sum plus
    RT_WORK_SLACK_S, at most RT_WORK_SHARE of the period. Neither is added to itself: a
    lateness that no margin removes (a starved machine) keeps the margin at that lateness
    instead of raising it tick after tick."""

    __slots__ = ("busy", "late", "period")

    def __init__(self, period: float) -> None:
        self.period = period
        self.busy = 0.0
        self.late = 0.0

    def observe(self, busy: float, late: float) -> None:
        """The world's work in the last period that may fall after a close (``busy``: ending
        the tick and publishing radio messages; with a latency not in whole ticks some are
        published in the answer window, so this overestimates), and how late the tick after it started
        (``late``), both in seconds. Each is kept at most at the cap: a stall of seconds is
        forgotten as fast as a cap's worth of work."""
        cap = RT_WORK_SHARE * self.period
        self.busy = min(cap, max(RT_WORK_DECAY * self.busy, busy, 0.0))
        self.late = min(cap, max(RT_WORK_DECAY * self.late, late, 0.0))

    @property
    def margin(self) -> float:
        return min(RT_WORK_SHARE * self.period, self.busy + self.late + RT_WORK_SLACK_S)

    def close(self, due: float) -> float:
        """When to stop taking answers to the tick due at ``due``: never before
        (1 − RT_WORK_SHARE) of its period, so a slow world cannot take the agents' time."""
        return due + self.period - self.margin


def _packed(cache: dict[int, tuple[Beacon, bytes]], b: Beacon) -> bytes:
    """``pack_beacon(b)``, once per beacon object while ``cache`` lives (a broadcast reaches
    many receivers)."""
    hit = cache.get(id(b))
    if hit is None or hit[0] is not b:
        hit = cache[id(b)] = (b, pack_beacon(b))
    return hit[1]


class RadioBatches:
    """A realtime world's radio deliveries, grouped (a sans-I/O piece: the radio's routes
    in, deliveries out). A beacon is heard at the first tick starting at or after its
    arrival, as in lockstep. One that arrives just as a tick starts (a latency of whole
    ticks) goes inside that tick's message (:meth:`for_tick`), in lockstep's order (by
    sender). The others are grouped by the instant they arrive at: every beacon of one
    instant reaches its receiver in one ``RadioMsg`` naming the tick it is for, in the order
    sent, at most ``limit`` bytes of beacons a message (a larger beacon goes alone), on one
    timer of the world (:meth:`take`, :meth:`messages`)."""

    __slots__ = ("_due", "_ticks", "limit", "world")

    def __init__(self, world: str, limit: int = RADIO_BATCH_BYTES) -> None:
        self.world, self.limit = world, limit
        self._due: dict[tuple[float, int], dict[int, list[Beacon]]] = {}
        self._ticks: dict[int, dict[int, list[Beacon]]] = {}

    def add(self, uav: int, beacon: Beacon, delay_s: float, at: int, exact: bool) -> None:
        """The radio delivers ``beacon`` to ``uav`` after ``delay_s``, to be heard at tick
        ``at``; ``exact``: it arrives as ``at`` starts."""
        into = self._ticks.setdefault(at, {}) if exact else self._due.setdefault((delay_s, at), {})
        into.setdefault(uav, []).append(beacon)

    def take(self) -> list[tuple[float, int, dict[int, list[Beacon]]]]:
        """The deliveries between ticks added since the last call: per instant (delay, in
        the order first seen) the tick they are for and the beacons per receiver."""
        out, self._due = self._due, {}
        return [(delay_s, at, per) for (delay_s, at), per in out.items()]

    def for_tick(self, k: int) -> dict[int, list[Beacon]]:
        """The beacons that arrive as tick ``k`` starts, per receiver, by sender."""
        per = self._ticks.pop(k, {})
        for bs in per.values():
            bs.sort(key=lambda b: b.sender)
        return per

    def messages(self, at: int, per: dict[int, list[Beacon]]) -> list[tuple[int, bytes]]:
        """The radio messages (receiver, payload) carrying ``per`` for tick ``at``,
        receivers in increasing order."""
        cache: dict[int, tuple[Beacon, bytes]] = {}
        msgs: list[tuple[int, bytes]] = []
        for uav in sorted(per):
            run: list[bytes] = []
            size = 0
            for b in per[uav]:
                part = _packed(cache, b)
                if run and size + len(part) > self.limit:
                    msgs.append((uav, encode_radio(uav, at, run, self.world)))
                    run, size = [], 0
                run.append(part)
                size += len(part)
            msgs.append((uav, encode_radio(uav, at, run, self.world)))
        return msgs

    def clear(self) -> None:
        self._due.clear()
        self._ticks.clear()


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
    supervisor_timeout_s: float = 30.0
    router_grace_s: float = 60.0  # how long the run waits for a lost router (or its own lost link) to come back
    settle_s: float = 10.0  # after a reconnection: how long the agents' tokens may take to reappear
    checkpoint_every: int = 100  # lockstep: a checkpoint at most every this many ticks (0: none; checkpoint.py)
    resume: Checkpoint | None = None  # continue the run directory ``out`` from this checkpoint


class _Stop(Exception):
    """Ends the world's task group: ``reason`` becomes the run's ``end_reason``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(detail or reason)
        self.reason = reason
        self.detail = detail


class _World:
    def __init__(self, spec: MissionSpec, cfg: WorldConfig, bus: ZenohBus, halt: threading.Event) -> None:
        self.spec, self.cfg, self.bus = spec, cfg, bus
        self.keys = RunKeys(cfg.run_id)
        self.zid = bus.zid
        self.sim: WorldSim | None = None
        self.roster = Roster(spec.max_uavs)
        g = spec.params
        self.max_command = max_encoded_delta(g.nx, g.ny) + 4096 + int(spec.params.payload_cap)
        # control traffic in arrival order (a command after the token it depends on), apart
        # from telemetry, reports and supervisor replies
        self.control: BoundedQueue[Received | LivelinessChange] = BoundedQueue(
            65536, max_bytes=max(64 * 1024 * 1024, 4 * spec.max_uavs * self.max_command))
        self.telemetry_in: BoundedQueue[Received] = BoundedQueue(4096, "drop_oldest", max_bytes=8 * 1024 * 1024)
        self.reports: BoundedQueue[Received] = BoundedQueue(4096, max_bytes=max(64 * 1024 * 1024,
                                                                                2 * spec.max_uavs * self.max_command))
        self.replies: BoundedQueue[Received] = BoundedQueue(1024, max_bytes=1024 * 1024)
        self.supervisors: dict[str, set[str]] = {}  # host → Zenoh ids of its live supervisor(s)
        self._req = 0
        self._pubs: dict[tuple[str, int, bool], zenoh.Publisher] = {}
        self._tick_sent_at: float | None = None
        self.answer_ms: dict[int, Recent] = {}  # the last answers' times, per agent
        self.agent_telemetry: dict[int, dict[str, Any]] = {}
        self.rejected = Rejections(log)
        self.duplicate_worlds: set[str] = set()
        self.wait_s = 0.0  # wall time spent waiting for agents (lockstep)
        self.k = 0  # the tick being worked on
        self.answered: dict[int, int] = {}  # uav → tick of its last command taken (duplicates are incidents)
        self.answer_bytes: dict[int, bytes] = {}  # uav → that command as received (an identical resend is no conflict)
        self.sent: dict[int, bytes] = {}  # uav → the tick message of the current tick (resent after a lost link)
        self.link_lost = False  # token losses are held: this world may have lost its link (settled by _recover)
        self.recovered_at = 0.0  # when the last recovery settled who is there
        self.router_down = False  # this world saw its router gone (router_lost recorded, router_back not yet)
        self.last_beat = time.monotonic()  # the heartbeat: when this process last ran
        self.last_stall = 0.0  # when it last found itself stalled (frozen, starved) for longer than STALL_S
        self.tg: asyncio.TaskGroup | None = None
        self.recovering: asyncio.Task[None] | None = None
        self.halt = halt  # set by a signal: ends a rebuild (a thread cannot be cancelled)
        self.start_tick = 0  # the first tick this process flies (K + 1 when it resumes from tick K)
        self.rebuilt: dict[int, AgentCore] = {}  # resuming: the world's own copy of each agent's rebuilt core
        self.checkpoints = 0
        self.age_reports: dict[int, tuple[tuple[int, ...], int]] = {}  # uav → neighbour ages of its final report
        self.reports_missing: list[int] = []  # agents expected to report whose final map never came

    # -- set-up ----------------------------------------------------------------------------

    def claim(self) -> None:
        """This run's world token; refuse if another world of the run is live (before
        anything is written: a refused world leaves the run directory alone)."""
        others = self.bus.claim(self.keys.world_alive(self.zid), self.keys.all_worlds_alive)
        if others:
            raise ClaimError(f"run {self.cfg.run_id} already has a live world ({others[0].rsplit('/', 1)[1]}): "
                             f"refusing to start a second one")

    def resume(self) -> None:
        """Rebuild the state at the checkpoint's tick (sim_world/checkpoint.py) and append to
        the run directory from there (what was written after it goes)."""
        cp = self.cfg.resume
        assert cp is not None
        log.info("rebuilding the run's state at tick %d", cp.tick)
        engine = rebuild(self.spec, cp, str(self.cfg.out / "checkpoint.json"), self.halt.is_set)
        sim = self.sim = engine.sim
        sim.engine = "zenoh"
        sim.rec = RunRecorder(self.cfg.out, {}, resume=cp.offsets)
        sim.extra["resumed_from"] = cp.tick
        self.rebuilt = engine.agents
        self.start_tick = cp.tick + 1

    def declare(self) -> None:
        k = self.keys
        if self.sim is None:
            self.sim = WorldSim(self.spec, self.cfg.out, "zenoh", keep_history=False)
        self.sim.on_event = self._publish_event
        self.bus.subscribe(k.all_commands, self.control, max_payload=self.max_command)  # type: ignore[arg-type]
        self.bus.watch_liveliness(k.all_alive, self.control)  # type: ignore[arg-type]
        self.bus.subscribe(k.all_reports, self.reports, max_payload=self.max_command)
        self.bus.subscribe(k.supervisor_reply, self.replies, max_payload=4096)
        self.bus.subscribe(k.all_agent_telemetry, self.telemetry_in, max_payload=MAX_TELEMETRY)
        self.status_pub = self.bus.publisher(k.world_status, MSGPACK)
        self.sup_pub = self.bus.publisher(k.supervisor_request, MSGPACK)
        self.swarm_pub = self.bus.telemetry_publisher(k.telemetry_swarm)
        self.event_pub = self.bus.publisher(k.telemetry_events, JSON, block=False)
        self.coverage_pub = self.bus.telemetry_publisher(k.telemetry_coverage)
        self.scenario_pub = self.bus.telemetry_publisher(k.telemetry_scenario)
        self._uav_pubs: dict[int, TelemetryPublisher] = {}
        resolved = self.spec.to_dict() | {"run_id": self.cfg.run_id, "engine": "zenoh", "clock": self.cfg.clock,
                                          "speed": self.cfg.speed}
        self._scenario_json = json.dumps(resolved).encode()
        self.bus.serve(k.world_scenario, self._scenario_json, JSON)  # agents without a scenario file ask
        # declared now, not at the first tick: 100 declarations take 20 ms, and in realtime
        # that made tick 1 start late
        for i in range(self.spec.uavs):
            self._pub("tick", i)
            self._uav_pub(i)
            if self.cfg.clock == "realtime":
                self._pub("radio", i)

    def _pub(self, kind: str, i: int) -> zenoh.Publisher:
        """Per-UAV publishers, declared on first use (spawned UAVs get theirs late). To a UAV
        whose process is unresponsive they drop under congestion instead of blocking: a
        message held for a process behind a cut link would back up the router's queue and
        stall the traffic of everybody else (what is dropped, it would not have answered)."""
        lossy = not self.roster[i].responsive
        pub = self._pubs.get((kind, i, lossy))
        if pub is None:
            key = {"tick": self.keys.tick, "radio": self.keys.radio}[kind](i)
            pub = self._pubs[(kind, i, lossy)] = self.bus.publisher(key, MSGPACK, block=not lossy)
        return pub

    def _uav_pub(self, i: int) -> TelemetryPublisher:
        pub = self._uav_pubs.get(i)
        if pub is None:
            pub = self._uav_pubs[i] = self.bus.telemetry_publisher(self.keys.telemetry_uav(i))
        return pub

    @property
    def world(self) -> WorldSim:
        assert self.sim is not None
        return self.sim

    # -- inbound -----------------------------------------------------------------------

    def _publish_event(self, rec: dict[str, Any]) -> None:
        self.event_pub.put(json.dumps(rec).encode())

    def _effects(self, k: int, fx: list[Effect]) -> None:
        sim = self.world
        for e in fx:
            if e.kind == "fail":
                fields = dict(e.fields)
                scripted = bool(fields.pop("scripted", False))
                if e.uav < sim.x.size:
                    sim.fail(k, e.uav, e.name, scripted=scripted, **fields)
            elif e.kind == "rejoin":
                sim.rejoin(k, e.uav)
            elif e.kind == "event":
                sim.event(k, e.name, uav=e.uav, **e.fields)
            # "bound" is handled where a process event waits for it

    def _on_liveliness(self, k: int, ch: LivelinessChange) -> None:
        if not ch.alive and ch.at < self.recovered_at:
            return  # a loss a recovery has since settled (by asking the router who is there)
        if not ch.alive and (not ch.connected or self._stalled_since(time.monotonic() - AFTER_STALL_S)):
            # this world lost its router (the router died, or this process was frozen past its
            # lease and the router dropped it; thawed, it reconnects at once): every remote
            # token vanishes at once. Not the agents' failure — the run pauses, and who is
            # really gone is settled once the link is back (_recover).
            # (A loss soon after a stall may also be real: _recover settles every one of them.)
            self.link_lost = True
            if not ch.connected:
                self._router_down()
            return
        p = self.keys.parse(ch.key)
        if p is None:
            self.rejected.add("liveliness: not a token of this run's schema", ch.key[:80])
            return
        if p.kind == "alive_supervisor":
            assert p.host is not None and p.zid is not None
            zids = self.supervisors.setdefault(p.host, set())
            (zids.add if ch.alive else zids.discard)(p.zid)
            if not zids:
                del self.supervisors[p.host]
            return
        if p.kind == "alive_world":
            if p.zid is not None and p.zid != self.zid and ch.alive and p.zid not in self.duplicate_worlds:
                self.duplicate_worlds.add(p.zid)
                if len(self.duplicate_worlds) <= 100:
                    self.world.event(k, "duplicate_world_refused", zid=p.zid)
            return
        if p.kind != "alive_agent" or p.uav not in self.roster:
            self.rejected.add("liveliness: a token for a UAV id this run does not have")
            return
        assert p.uav is not None and p.zid is not None
        self._effects(k, self.roster.token(p.uav, p.zid, ch.alive, k))

    def _on_command(self, k: int, r: Received, answers: dict[int, Answer]) -> int | None:
        """Handle one command; returns the UAV id if it answered tick ``k``."""
        p = self.keys.parse(r.key)
        if p is None or p.kind != "command" or p.uav not in self.roster:
            self.rejected.add("command: on a key of no UAV of this run", r.key[:80])
            return None
        assert p.uav is not None
        sim, uav = self.world, p.uav
        try:
            msg = decode_command(r.payload, uav, self.spec.max_uavs - 1, self.max_command,
                                 int(self.spec.params.payload_cap))
        except ProtocolError as exc:
            self.rejected.add(exc.reason, str(exc))
            return None
        if uav >= sim.x.size:
            self.rejected.add("command: from a UAV that does not fly (yet)")
            return None
        view = self.roster[uav]
        if msg.agent != view.zid:
            self.rejected.add("command: not from the process that flies this UAV")
            return None
        view.last_command_tick = max(view.last_command_tick, msg.tick)
        if not self.roster.accepts(uav, msg.agent):
            return None  # failed, frozen, being replaced: its answer does not count
        b = msg.beacon
        lockstep = self.cfg.clock == "lockstep"
        if lockstep and msg.tick == k and (b.tick != k or (b.x, b.y, b.phi) != sim.sent_pose(uav)):
            # the agent's beacon echoes the pose of the tick it answers: this one was not sent
            # by the agent (and was not taken), whoever sent it
            self.rejected.add("command: its beacon does not carry the pose the world sent")
            return None
        if self.answered.get(uav, -1) >= msg.tick:
            if msg.tick == self.answered[uav] and r.payload == self.answer_bytes.get(uav):
                return None  # the same answer again (a tick resent after a lost link): nothing new
            # an agent answers a tick once: one of the two (the one taken, perhaps) was forged
            sim.incident("two answers from one agent's process for one tick (a forged or duplicated sender)")
            self.rejected.add("command: a second answer for an answered tick")
            return None
        if msg.tick > k:  # no agent can answer a tick not yet sent: forged
            self.rejected.add("command: for a tick not yet sent")
            return None
        if msg.tick < k:  # an answer for a past tick: counted in both clocks
            view.late += 1
            if lockstep:
                return None  # lockstep: not taken; realtime: the newest command holds
        self.answered[uav] = msg.tick
        self.answer_bytes[uav] = r.payload
        if self._tick_sent_at is not None:
            ms = self.answer_ms.get(uav)
            if ms is None:
                ms = self.answer_ms[uav] = Recent(ANSWERS_KEPT)
            ms.add(1000.0 * (time.perf_counter() - self._tick_sent_at))
        answers[uav] = Answer(msg.w, msg.target_x, msg.target_y, msg.beacon, msg.known)
        return uav

    def _dispatch(self, k: int, item: Received | LivelinessChange, answers: dict[int, Answer]) -> int | None:
        if isinstance(item, LivelinessChange):
            self._on_liveliness(k, item)
            return None
        return self._on_command(k, item, answers)

    def _drain(self, k: int, answers: dict[int, Answer]) -> None:
        while not self.control.empty():
            self._dispatch(k, self.control.get_nowait(), answers)

    async def telemetry_reader(self) -> None:
        """Agent telemetry (JSON), checked field by field; kept only from the bound process."""
        while True:
            r = await self.telemetry_in.get()
            p = self.keys.parse(r.key)
            if p is None or p.kind != "telemetry_agent" or p.uav not in self.roster:
                self.rejected.add("agent telemetry: on a key of no UAV of this run")
                continue
            assert p.uav is not None
            try:
                data = decode_agent_telemetry(r.payload, p.uav, self.spec.max_uavs - 1)
            except ProtocolError as exc:
                self.rejected.add(f"agent {exc.reason}", str(exc))
                continue
            if data["zid"] != self.roster[p.uav].zid:
                self.rejected.add("agent telemetry: not from the process that flies this UAV")
                continue
            self.agent_telemetry[p.uav] = data

    # -- outbound ----------------------------------------------------------------------

    def _send_ticks(self, k: int, deliveries: dict[int, list[Beacon]]) -> list[int]:
        sim = self.world
        rec = self.roster.recipients(range(sim.x.size))
        realtime = self.cfg.clock == "realtime"
        self.sent.clear()
        cache: dict[int, tuple[Beacon, bytes]] = {}  # a beacon is packed once for all its receivers
        for i in rec:
            pose = sim.pose(i)
            zid = self.roster[i].zid
            assert zid is not None
            data = self.sent[i] = encode_tick(i, k, pose.x, pose.y, pose.phi,
                                              [_packed(cache, b) for b in deliveries.get(i, ())],
                                              self.zid, zid, realtime)
            self._pub("tick", i).put(data)
        return rec

    # -- a lost link, a stalled world ---------------------------------------------------

    async def heartbeat(self) -> None:
        """Notes when this process could not run for longer than STALL_S (SIGSTOP, a starved
        machine): a lockstep deadline that expired meanwhile is not the agents' fault, and
        token losses soon after may be this world's own dropped link."""
        self.last_beat = time.monotonic()
        while True:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            if now - self.last_beat > STALL_S:
                self.last_stall = now
                log.warning("this world did not run for %.1f s", now - self.last_beat)
            self.last_beat = now

    def _stalled_since(self, t: float) -> bool:
        return self.last_stall > t or time.monotonic() - self.last_beat > STALL_S

    def _router_down(self) -> None:
        if not self.router_down:
            self.router_down = True
            log.warning("lost the router at tick %d: pausing the run", self.k)
            self.world.event(self.k, "router_lost")

    async def _recover(self) -> None:
        """After a lost link (or a stall): wait for the router, up to ``router_grace_s``, then
        settle who is really present — every bound process whose token is not there within
        ``settle_s`` is lost, every process refused meanwhile because its predecessor still
        seemed present is bound — and go on. Past the grace the run ends (``router_lost``).
        A link lost again while settling starts over."""
        present: set[tuple[int, str]] = set()
        asked = 0.0
        while True:
            if not self.bus.connected():
                self._router_down()
                deadline = time.monotonic() + self.cfg.router_grace_s
                while not self.bus.connected():  # Zenoh reconnects by itself; it has no event to await
                    if time.monotonic() > deadline:
                        raise _Stop("router_lost", f"no router within {self.cfg.router_grace_s:g} s")
                    await asyncio.sleep(0.1)
            was_down = self.router_down
            if self.router_down:
                self.router_down = False
                log.info("the router is back at tick %d", self.k)
                self.world.event(self.k, "router_back")
            expected = {i: v.zid for i, v in self.roster.views.items() if v.zid is not None and v.token
                        and v.state in RECIPIENTS | {"frozen", "killing", "replacing"}}
            # after a router restart the agents reconnect one by one: give them ``settle_s``.
            # When the router stayed (this world stalled) its answer is the truth — once two
            # answers in a row, each complete (back before its timeout: on a starved machine a
            # query cut short misses answers), name the same missing agents.
            deadline = time.monotonic() + self.cfg.settle_s
            settled, missing_before, timeout = False, None, 1.0
            while self.bus.connected():
                asked = time.monotonic()  # the answer reflects every loss handed over before this
                keys = await asyncio.to_thread(self.bus.tokens, self.keys.all_agents_alive, timeout)
                took = time.monotonic() - asked
                if not self.bus.connected():
                    break  # the answer may be empty for want of a router, not of agents
                present = {(p.uav, p.zid) for p in map(self.keys.parse, keys)
                           if p is not None and p.kind == "alive_agent" and p.uav is not None and p.zid is not None}
                missing = {i for i, z in expected.items() if (i, z) not in present}
                complete = took < 0.9 * timeout
                log.info("asked the router who is there at tick %d: %d of %d agents present (%.2f s%s)",
                         self.k, len(expected) - len(missing), len(expected), took,
                         "" if complete else ", cut short by its timeout")
                if not missing or time.monotonic() > deadline or (
                        not was_down and complete and missing == missing_before):
                    settled = True
                    break
                missing_before = missing if complete else None
                timeout = timeout if complete else min(2 * timeout, 4.0)  # a blocking query: bounded
                await asyncio.sleep(0.2)
            if settled:
                break
        self.link_lost = False
        self.recovered_at = asked
        k = self.k
        for i, z in sorted(expected.items()):
            if (i, z) not in present and z is not None:
                self._effects(k, self.roster.token(i, z, False, k))
        for i, z in sorted(present):  # refused while its predecessor's loss was held: bind it now
            v = self.roster.views.get(i)
            if v is not None and v.zid != z and not v.token and v.state in ("absent", "replacing", "failed"):
                self._effects(k, self.roster.token(i, z, True, k))

    def _resend(self, uavs: set[int]) -> None:
        """The current tick again, byte for byte, to those that have not answered it."""
        for i in sorted(uavs):
            if i in self.sent:
                self._pub("tick", i).put(self.sent[i])

    # -- failure injection -------------------------------------------------------------

    async def _until(self, k: int, done: Callable[[], bool], timeout: float) -> bool:
        """Handle incoming traffic until ``done()`` holds; False on timeout."""
        scratch: dict[int, Answer] = {}
        self._drain(k, scratch)
        while True:
            if done():
                return True
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout):
                    while not done() and not self.link_lost:
                        self._dispatch(k, await self.control.get(), scratch)
            if not self.link_lost:
                return done()
            await self._recover()  # and wait again: the time the link was gone does not count

    async def _ask(self, k: int, action: str, uav: int, event: int) -> None:
        """Ask the supervisors to act, as scenario event ``event`` says; the answer must come
        from a live supervisor. No answer (or a refusal) ends the run honestly — at once
        when no supervisor is left to answer (liveliness is followed while it waits)."""
        self._req += 1
        req = self._req
        while not self.replies.empty():  # nothing was asked since the last answer
            self.replies.get_nowait()
            self.rejected.add("supervisor reply: not asked for")
        self.sup_pub.put(encode(SupervisorRequest(req, action, uav, event, self.zid)))
        scratch: dict[int, Answer] = {}
        none_since: float | None = None  # since when no supervisor's token has been seen
        try:
            async with asyncio.timeout(self.cfg.supervisor_timeout_s):
                while True:
                    try:
                        async with asyncio.timeout(0.5):
                            r = await self.replies.get()
                    except TimeoutError:
                        self._drain(k, scratch)  # who left, meanwhile
                        if self.supervisors or self.link_lost:
                            none_since = None
                        elif none_since is None:
                            none_since = time.monotonic()
                        elif time.monotonic() - none_since >= SUPERVISOR_GONE_S:  # not a blip of its link
                            raise _Stop("injection_failed", f"no supervisor is left to carry out '{action} "
                                                            f"{uav}'") from None
                        continue
                    try:
                        rep = decode_supervisor_reply(r.payload)
                    except ProtocolError as exc:
                        self.rejected.add(exc.reason, str(exc))
                        continue
                    if rep.supervisor not in self.supervisors.get(rep.host, set()):
                        self._drain(k, scratch)  # its token may be back, with the news still queued
                    if rep.supervisor not in self.supervisors.get(rep.host, set()):
                        self.rejected.add("supervisor reply: not from a live supervisor of this run")
                        continue
                    if rep.req == req:
                        break
        except TimeoutError:
            raise _Stop("injection_failed", f"no supervisor answered '{action} {uav}' "
                                            f"within {self.cfg.supervisor_timeout_s:g} s") from None
        if not rep.ok:
            self.world.incident(f"a supervisor could not {action} an agent")
            log.warning("supervisor %s: %s", rep.host, rep.detail)

    async def _inject(self, k: int, ev: Event, index: int) -> None:
        """Carry out a process event at tick k, before tick k is sent (so it is exact)."""
        sim, roster, i = self.world, self.roster, ev.uav
        assert i is not None
        view = roster[i]
        if ev.kind == "kill":
            self._effects(k, roster.apply(i, "kill", k))
            await self._ask(k, "kill", i, index)
            if not view.token:  # gone already (frozen past its lease): no loss of it to wait for
                self._effects(k, roster.apply(i, "vanish", k))  # "killed", as the single-process engine says
            elif not await self._until(k, lambda: bool(sim.failed[i]), 15.0):
                # the supervisor said "killed", yet the process is still there: the UAV is
                # lost as scripted, but the failure the run was to show did not happen
                sim.incident("a supervisor reported a kill whose process kept its liveliness token")
                self._effects(k, roster.apply(i, "vanish", k, reason="killed (liveliness token still present)"))
        elif ev.kind == "freeze":
            await self._ask(k, "freeze", i, index)
            self._effects(k, roster.apply(i, "freeze", k))
            sim.freeze(k, i)
        elif ev.kind == "thaw":
            await self._ask(k, "thaw", i, index)
            self._effects(k, roster.apply(i, "thaw", k))
            sim.thaw(k, i)
            if not view.token:  # the lease expired while it was frozen: wait for it to reconnect
                await self._until(k, lambda: view.token, 15.0)
        elif ev.kind in ("restart", "spawn"):
            gen = view.generation
            self._effects(k, roster.apply(i, "replace", k))
            await self._ask(k, ev.kind, i, index)
            if not await self._until(k, lambda: view.generation > gen and view.token, 60.0):
                raise _Stop("injection_failed", f"agent {i} did not come up within 60 s after {ev.kind}")
            if ev.kind == "spawn":
                sim.add_uav(k, ev)
            else:
                sim.restarted(k, i)

    def _telemetry(self, k: int, m: TickMetrics) -> None:
        """Telemetry of tick ``k`` (its poses and commands, as recorded), for whoever listens."""
        sim = self.world
        every = k % self.cfg.telemetry_every == 0
        uav_wanted = every and any(self._uav_pub(i).wanted for i in range(sim.x.size))
        if not (self.swarm_pub.wanted or uav_wanted or (every and (self.coverage_pub.wanted
                                                                   or self.scenario_pub.wanted))):
            return
        pose, w = sim.trajectory[-1], sim.commands[-1]
        n = pose.shape[0]
        status = ["failed" if sim.failed[i] else ("active" if self.roster[i].responsive else "unresponsive")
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
                pub.put(json.dumps(u | {"tick": k, "misses": self.roster[i].misses,
                                        "neighbours": tel.get("neighbours"), "known": tel.get("known")}).encode())

    # -- phases --------------------------------------------------------------------------

    def _present(self) -> list[int]:
        return [i for i in range(self.spec.uavs) if self.roster[i].state == "active" and self.roster[i].token]

    async def wait_for_agents(self) -> None:
        answers: dict[int, Answer] = {}
        need_sup = any(ev.kind in PROCESS_KINDS for ev in self.spec.events)
        try:
            async with asyncio.timeout(self.cfg.wait_agents_s):
                while not (len(self._present()) == self.spec.uavs and (self.supervisors or not need_sup)):
                    self._dispatch(0, await self.control.get(), answers)
        except TimeoutError:
            present = set(self._present())
            missing = [i for i in range(self.spec.uavs) if i not in present]
            what = f"agents {missing}" if missing else "a supervisor (the scenario injects process events)"
            raise _Stop("agents_missing", f"{what} did not appear within {self.cfg.wait_agents_s:g} s") from None
        self.status_pub.put(encode(StatusMsg("ready", 0, "all agents present", self.zid)))
        self.world.start = time.perf_counter()  # wall_s counts the mission, not the start-up
        log.info("all %d agents present; starting %s run %s", self.spec.uavs, self.cfg.clock, self.cfg.run_id)

    def _quiet(self) -> bool:
        """Whether the run is, so far, the pure outcome of its scenario and seed with every UAV
        flying and answering: the condition for a checkpoint (sim_world/checkpoint.py)."""
        sim = self.world
        return (sim.x.size == self.spec.uavs and not sim.frozen and not bool(sim.failed.any())
                and not sim.unscripted_losses and not sim.incidents and self.roster.unscripted_misses == 0
                and all((v := self.roster[i]).state == "active" and v.responsive and v.token
                        for i in range(self.spec.uavs)))

    def _checkpoint(self, k: int) -> None:
        """Checkpoint the end of tick ``k`` (its rows are written first)."""
        sim = self.world
        sim.write_tick()
        assert sim.rec is not None
        write_checkpoint(self.cfg.out, Checkpoint(self.cfg.run_id, k, sim.rec.sync(), state_digest(sim)))
        self.checkpoints += 1
        # for watchers only (not recorded: the recording of a resumed run is the uninterrupted one's)
        self._publish_event({"tick": k, "t": round(k * self.spec.params.T, 6), "event": "checkpoint"})

    def _check_rebuilt(self, k: int, deliveries: dict[int, list[Beacon]], answers: dict[int, Answer]) -> None:
        """The first tick of a resumed run: every agent's answer must be the one the world's
        own rebuilt copy of that agent gives; else the agent rebuilt another state."""
        sim = self.world
        for i, a in sorted(answers.items()):
            core = self.rebuilt.get(i)
            if core is None:
                continue
            cmd, _ = core.step(k, sim.pose(i), deliveries.get(i, ()))
            if not (np.array_equal([a.w, a.target_x, a.target_y], [cmd.w, cmd.target_x, cmd.target_y], equal_nan=True)
                    and a.known == core.map.known_cells()):
                sim.incident(f"agent {i}: its answer to the resumed tick is not the rebuilt state's")
        self.rebuilt = {}

    async def lockstep(self) -> str:
        sim, spec = self.world, self.spec
        last: tuple[int, TickMetrics] | None = None
        if self.start_tick:
            sim.event(self.start_tick, "run_resumed", from_tick=self.start_tick - 1)
        every = self.cfg.checkpoint_every
        for k in range(self.start_tick, spec.max_ticks + 1):
            self.k = k
            if every and k > self.start_tick and k % every == 0 and self._quiet():
                self._checkpoint(k - 1)
            events = sim.due_events_indexed(k)
            if events:  # injecting can take a while (a supervisor's answer): write first
                sim.write_tick()
            for index, ev in events:
                await self._inject(k, ev, index)
            answers: dict[int, Answer] = {}
            self._drain(k, answers)
            answers.clear()  # nothing can answer k before k is sent
            deliveries = sim.deliver(k)
            rec = self._send_ticks(k, deliveries)
            t0 = self._tick_sent_at = time.perf_counter()
            # while the agents think: the recording of tick k − 1, ground truth of tick k,
            # telemetry of tick k − 1
            sim.write_tick()
            sim.measure(k)
            if last is not None:
                self._telemetry(*last)
                last = None
            await self._collect(k, rec, answers)
            self.wait_s += time.perf_counter() - t0
            if self.rebuilt:
                self._check_rebuilt(k, deliveries, answers)
            self._effects(k, self.roster.account(k, rec, answers, sorted(sim.frozen)))
            m, end = sim.end_tick(k, answers, write_later=True)
            last = (k, m)
            if end:
                self._telemetry(*last)
                return self._ending(end)
        return "duration"

    async def _collect(self, k: int, rec: list[int], answers: dict[int, Answer]) -> None:
        """Wait until every waited-for agent answered tick ``k`` or ``deadline_s`` passed. A
        deadline that passed while this world had lost its router, or could not run, is not
        the agents': the link is recovered, the tick resent to those that did not answer, and
        the wait starts again (the run stays exact)."""
        sim = self.world
        waiting = self.roster.waited(rec)
        while True:
            started = time.monotonic()
            # one timer per tick, not per message: the wait is the hot path of lockstep
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.spec.deadline_s):
                    while waiting and not self.link_lost:
                        uav = self._dispatch(k, await self.control.get(), answers)
                        if uav is not None:
                            waiting.discard(uav)
                        if sim.failed.any():
                            waiting = {i for i in waiting if not sim.failed[i] or self.roster[i].state == "returning"}
            self._drain(k, answers)
            waiting -= answers.keys()
            if not self.link_lost and not self._stalled_since(started):
                return
            await self._recover()
            waiting = self.roster.waited(rec) - answers.keys()
            if not waiting:
                return
            self._resend(waiting)

    def _ending(self, reason: str) -> str:
        """When the launcher dies, all its children get SIGTERM at once and the agents' exits
        may reach the world before its own signal: that run was interrupted, not emptied."""
        owner_gone = self.cfg.owner_pid is not None and os.getppid() != self.cfg.owner_pid
        return "interrupted" if reason == "no_uav_left" and owner_gone else reason

    async def realtime(self) -> str:
        sim, spec, loop = self.world, self.spec, asyncio.get_running_loop()
        period = spec.params.T / self.cfg.speed
        sim.radio.realtime = True
        radio_s = 0.0  # time spent publishing radio messages since the last tick started
        batches = RadioBatches(self.zid)
        # deliveries between ticks in the air: number -> (messages, timer), and by when
        in_air: dict[int, tuple[list[tuple[int, bytes]], asyncio.TimerHandle]] = {}
        by_when: list[tuple[float, int]] = []
        numbers = itertools.count()

        def publish(msgs: list[tuple[int, bytes]]) -> None:
            nonlocal radio_s
            t0 = time.perf_counter()
            for j, payload in msgs:
                self._pub("radio", j).put(payload)
            radio_s += time.perf_counter() - t0

        def deliver(n: int) -> None:
            publish(in_air.pop(n)[0])

        def arrived_by(t: float) -> None:
            """Deliver now what arrives by ``t`` (a tick's start), its timer or not: a world
            that starts a tick late sends first what was due by then (1 µs: floating point)."""
            while by_when and by_when[0][0] <= t + 1e-6:
                _, n = heapq.heappop(by_when)
                if n in in_air:
                    in_air[n][1].cancel()
                    deliver(n)

        sim.on_route = batches.add
        t_start = loop.time()
        jitter = Recent(JITTER_KEPT)
        latest: dict[int, Answer] = {}
        margin = RealtimeMargin(period)
        end_work = 0.0
        try:
            for k in range(spec.max_ticks + 1):
                self.k = k
                due = t_start + k * period
                await asyncio.sleep(max(0.0, due - loop.time()))
                late = loop.time() - due
                jitter.add(late * 1000.0)
                if k > 0:
                    margin.observe(end_work + radio_s, late)
                radio_s = 0.0
                for index, ev in sim.due_events_indexed(k):
                    await self._inject(k, ev, index)
                sim.deliver(k)  # nothing is queued in realtime: beacons go inside ticks or by timers
                arrived_by(due)
                deliveries = batches.for_tick(k)
                rec = self._send_ticks(k, deliveries)
                sent_to = set(rec)
                # a frozen process is sent what it would have heard, as before there were
                # ticks carrying beacons: it hears them when it thaws (lockstep holds them)
                publish(batches.messages(k, {j: bs for j, bs in deliveries.items() if j not in sent_to}))
                fresh: dict[int, Answer] = {}
                # answers are taken until the world must end the tick for the next to start
                # on time: its own work (milliseconds, growing with the swarm) comes out of
                # the period, not after it
                close = margin.close(due)
                while loop.time() < close:
                    try:
                        async with asyncio.timeout(max(0.0, close - loop.time())):
                            item = await self.control.get()
                    except TimeoutError:
                        break
                    self._dispatch(k, item, fresh)
                ended = loop.time()
                self._drain(k, fresh)
                if self.link_lost and self.recovering is None and self.tg is not None:
                    # the clock goes on (UAVs fly their last commands); who is really gone
                    # is settled once the link is back
                    self.recovering = self.tg.create_task(self._recover_realtime())
                latest.update(fresh)
                self._effects(k, self.roster.account(k, rec, fresh, sorted(sim.frozen)))
                # the last command of each agent holds; a beacon is sent once
                answers = {i: (fresh[i] if i in fresh else Answer(a.w, a.target_x, a.target_y, None))
                           for i, a in latest.items()}
                m, end = sim.end_tick(k, answers)
                # a delay counts from the tick's own time, when its beacons were sent, as in
                # lockstep, and a beacon is heard at the first tick starting at or after its
                # arrival: inside that tick when it arrives as the tick starts (a latency of
                # whole ticks, RadioBatches.for_tick), else on the radio key, one timer per
                # instant, the message naming that tick
                for delay_s, at, per in batches.take():
                    n, when = next(numbers), due + delay_s / self.cfg.speed
                    in_air[n] = (batches.messages(at, per), loop.call_at(when, deliver, n))
                    heapq.heappush(by_when, (when, n))
                self._telemetry(k, m)
                end_work = loop.time() - ended
                if end:
                    sim.extra["tick_jitter_ms_p50"] = round(float(np.percentile(jitter.values(), 50)), 3)
                    sim.extra["tick_jitter_ms_p99"] = round(float(np.percentile(jitter.values(), 99)), 3)
                    return self._ending(end)
            return "duration"
        finally:  # beacons still in the air when the run ends are not delivered
            for _, timer in in_air.values():
                timer.cancel()
            in_air.clear()
            batches.clear()
            sim.on_route = None

    async def _recover_realtime(self) -> None:
        try:
            await self._recover()
        finally:
            self.recovering = None

    def announce_end(self, reason: str) -> None:
        with contextlib.suppress(Exception):  # the router may be gone
            self.status_pub.put(encode(StatusMsg("ended", max(self.world.ticks - 1, 0), reason[:200], self.zid)))

    async def collect_reports(self, reason: str) -> dict[int, np.ndarray]:
        """Ask every agent for its final map ("ended") and take one report per bound process."""
        while not self.reports.empty():  # nothing sent before "ended" is a final report
            self.reports.get_nowait()
            self.rejected.add("report: sent before the mission ended")
        self.announce_end(reason)
        sim = self.world
        expect = {i for i, v in self.roster.views.items() if v.token and i not in sim.frozen and i < sim.x.size}

        async def again() -> None:  # an agent whose queue was full (or a lossy link) missed it
            while True:
                await asyncio.sleep(REANNOUNCE_S)
                self.announce_end(reason)

        async with asyncio.TaskGroup() as tg:
            repeater = tg.create_task(again())
            try:
                return await self._take_reports(expect)
            finally:
                repeater.cancel()

    async def _take_reports(self, expect: set[int]) -> dict[int, np.ndarray]:
        """One report per expected agent. The wait ends ``report_grace_s`` after the last
        report taken (every report extends it: a hundred agents ending at once on two cores
        take longer than one), and at the latest ``REPORT_CAP_S_PER_AGENT`` per agent later."""
        maps: dict[int, np.ndarray] = {}
        taken: dict[int, bytes] = {}
        sim = self.world
        g = sim.grid
        loop = asyncio.get_running_loop()
        grace = self.cfg.report_grace_s
        cap = loop.time() + grace + REPORT_CAP_S_PER_AGENT * len(expect)
        quiet = loop.time() + grace
        try:
            while not expect <= maps.keys():
                async with asyncio.timeout_at(min(cap, quiet)):
                    r = await self.reports.get()
                p = self.keys.parse(r.key)
                if p is None or p.kind != "report" or p.uav not in self.roster:
                    self.rejected.add("report: on a key of no UAV of this run")
                    continue
                assert p.uav is not None
                if r.payload == taken.get(p.uav):
                    continue  # sent again (the agent heard "ended" again): nothing new, not decoded again
                view = self.roster[p.uav]
                try:
                    rep = decode_report(r.payload, p.uav, self.spec.max_uavs - 1, self.max_command)
                    if rep.agent != view.zid:
                        raise ProtocolError("report: not from the process that flies this UAV")
                    if rep.tick != view.last_command_tick:  # the agent reports as of its last answer
                        raise ProtocolError("report: not as of the agent's last answer")
                    full = decode_delta(rep.map, g.nx, g.ny).as_grid(g.size)  # read-only
                    if int(full.max()) > rep.tick + 1:
                        raise ProtocolError("report: a cell seen after the tick it reports")
                    if hashlib.blake2b(full.tobytes(), digest_size=8).hexdigest() != rep.digest:
                        raise ProtocolError("report: its digest is not its map's")
                except ProtocolError as exc:
                    self.rejected.add(exc.reason, str(exc))
                    continue
                if rep.uav in maps:
                    if not np.array_equal(maps[rep.uav], full):
                        sim.incident("two different final maps from one agent's process (a forged sender)")
                    self.rejected.add("report: a second report from one agent")
                    continue
                taken[rep.uav] = bytes(r.payload)
                maps[rep.uav] = full
                self.age_reports[rep.uav] = (rep.ages, rep.age_sum)
                quiet = loop.time() + grace
        except TimeoutError:
            log.warning("no final map from agents %s", sorted(expect - maps.keys()))
        self.reports_missing = sorted(expect - maps.keys())
        return maps

    def extra(self) -> dict[str, Any]:
        roster = self.roster
        return {
            "clock": self.cfg.clock,
            "world_zid": self.zid,
            "deadline_misses": {str(i): v.misses for i, v in roster.views.items()},
            "late_commands": sum(v.late for v in roster.views.values()),
            "messages_rejected": self.rejected.total + sum(q.oversized for q in (self.control, self.telemetry_in,
                                                                                self.reports, self.replies)),
            "rejected_reasons": self.rejected.as_dict() | {
                f"{name}: larger than its key allows": q.oversized
                for name, q in (("control", self.control), ("telemetry", self.telemetry_in),
                                ("report", self.reports), ("supervisor reply", self.replies)) if q.oversized},
            "queue_dropped": {name: q.dropped for name, q in (("control", self.control),
                                                              ("telemetry", self.telemetry_in),
                                                              ("report", self.reports),
                                                              ("supervisor reply", self.replies))},
            "world_wait_s": round(self.wait_s, 3),
            "checkpoints_written": self.checkpoints,
            "answer_ms_p50": {str(i): round(float(np.percentile(ms.values(), 50)), 3)
                              for i, ms in sorted(self.answer_ms.items()) if len(ms)},
            "agents": {str(i): t for i, t in sorted(self.agent_telemetry.items())},
            # custom payloads the agents' policies could not send, as of their last telemetry
            "payloads_refused": sum(n for t in self.agent_telemetry.values()
                                    for r, n in t["rejected_reasons"].items() if r.startswith("beacon: own payload")),
            "agent_states": {str(i): s for i, s in roster.states().items()},
            "reports_missing": self.reports_missing,
            # the agents whose final report the world took (docs/outputs.md)
            **neighbour_age_summary(self.age_reports.values(), self.spec.params.T, AGE_OVERFLOW),
        }

    def account_integrity(self) -> None:
        """Fold what the agents saw that only a forger could cause, and the lockstep
        deadlines missed by agents not frozen on purpose, into the run's incidents."""
        sim = self.world
        for i, tel in sorted(self.agent_telemetry.items()):
            for what, n in tel.get("integrity", {}).items():
                sim.incident(f"agent {i}: {what}", n)
        if self.cfg.clock == "lockstep" and self.roster.unscripted_misses:
            sim.incident("lockstep ticks missed by agents not frozen on purpose (the trajectory is not "
                         "the seed's)", self.roster.unscripted_misses)

    async def mission(self) -> None:
        await self.wait_for_agents()
        reason = await (self.lockstep() if self.cfg.clock == "lockstep" else self.realtime())
        raise _Stop(reason)


async def _stopper(stop: asyncio.Event) -> None:
    await stop.wait()
    raise _Stop("interrupted", "stopped by signal")


async def run_world(spec: MissionSpec, cfg: WorldConfig, zconf: zenoh.Config) -> dict[str, Any]:
    """Fly the mission for the run's agents; returns the final summary. Raises
    :class:`ClaimError` (nothing written) when the run already has a live world."""
    loop = asyncio.get_running_loop()
    signals = install_stop_signals(loop)
    stop = signals.stop
    bus = ZenohBus(zconf)
    w = _World(spec, cfg, bus, signals.halt)  # halt: the same signal, for a rebuild in a thread
    reason, detail = "error", ""
    try:
        await asyncio.to_thread(w.claim)
        if cfg.resume is not None:
            await asyncio.to_thread(w.resume)
        w.declare()
        try:
            async with asyncio.TaskGroup() as tg:
                w.tg = tg
                tg.create_task(_stopper(stop))
                tg.create_task(w.telemetry_reader())
                tg.create_task(w.heartbeat())
                tg.create_task(w.mission())
        except* _Stop as group:
            first = group.exceptions[0]
            assert isinstance(first, _Stop)
            reason, detail = first.reason, first.detail
        if detail and reason != "interrupted":
            log.error("%s: %s", reason, detail)
        w.world.extra["end_detail"] = detail
        if reason == "interrupted":
            w.announce_end(reason)  # the agents leave; their maps are not waited for
            maps: dict[int, np.ndarray] = {}
        else:
            maps = await w.collect_reports(reason)
        w.account_integrity()
        w.world.extra.update(w.extra())
        return w.world.finish(reason, maps)
    finally:
        remove_stop_signals(loop)
        if w.sim is not None and not w.sim.finished:  # an error: keep what was recorded
            with contextlib.suppress(Exception):
                w.sim.extra.update(w.extra())
            w.sim.finish(reason)
        bus.close()
