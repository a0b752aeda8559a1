"""The agent process: one UAV as one asyncio program over Zenoh.

Structure: a single ``asyncio.TaskGroup`` holding four tasks — the tick loop, the
realtime radio inbox, a watcher of the world's liveliness and status, and a stopper
that ends the group on SIGTERM/SIGINT or when the world says the mission is over.
The decision logic is :class:`AgentCore` (sans-I/O); this module only moves bytes, and
checks every one of them where it arrives.

Identity. The agent claims its UAV id with a liveliness token ``alive/agent/<i>/<zid>``
(its session's Zenoh id) and refuses to start when another live process already holds
the id (exit 5). It binds to one world, the one whose first tick is addressed to this
process (ticks name the world and the agent process they are for), and from then on
takes ticks, beacons and status only from that world's messages; a tick addressed to
another process of the same id is not answered (the world flies the UAV with another
process: this one was replaced and waits for the end).

Ticks: the world sends ``TickMsg`` (pose + delivered beacons). If several are queued
(the agent was frozen or slow), beacons of all of them are merged and only the newest
tick is answered — a late answer would be useless to the world anyway. A tick must be
newer than every tick seen before and inside the mission; a second, different message for
a tick already seen, or one older than it, is counted as an *integrity* problem (something
other than this run's world is sending), reported in the agent's telemetry. The same tick
again byte for byte is the world asking again after it lost its link: the same answer is
sent again (at most ``MAX_RESENDS`` times). In a
lockstep run beacons arrive only inside ticks: a radio message is rejected.

Exit status: 0 after the world's "ended" or a signal (SIGTERM/SIGINT; 130 if it came
while the scenario was still being asked for); 3 when the world
disappears (liveliness lost, and not back within ``world_grace_s``, 30 s: a frozen world
may come back) mid-mission; 4 when
no world appears within ``world_timeout``; 5 when another process holds the UAV id. An
agent that lost its router (frozen past its lease) sees the world's token vanish too: it
waits up to ``world_timeout`` for Zenoh to reconnect instead of leaving.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import json
import logging
import sys
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from .beacon import Beacon
from .bus import BoundedQueue, LivelinessChange, Received, ZenohBus
from .core import AgentCore, Pose
from .coverage import encode_delta, max_encoded_delta
from .errors import ClaimError, ConfigError, Interrupted, PolicyError, ProtocolError, RunError
from .geometry import Grid
from .keys import RunKeys
from .mission import MissionSpec
from .rejections import Rejections
from .stopping import install_stop_signals, remove_stop_signals
from .wire import (
    JSON,
    MSGPACK,
    RADIO_BATCH_BYTES,
    CommandMsg,
    ReportMsg,
    StatusMsg,
    TickMsg,
    decode_json,
    decode_radio,
    decode_status,
    decode_tick,
    encode,
)

__all__ = ["EXIT_CLAIMED", "EXIT_NO_WORLD", "EXIT_OK", "EXIT_POLICY", "EXIT_SIGNAL", "EXIT_WORLD_GONE",
           "AgentConfig",
           "core_from_scenario", "fetch_scenario", "remote_policies", "run_agent"]

log = logging.getLogger("antiflock.agent")
EXIT_OK, EXIT_WORLD_GONE, EXIT_NO_WORLD, EXIT_CLAIMED, EXIT_POLICY, EXIT_SIGNAL = 0, 3, 4, 5, 6, 130
MAX_SCENARIO_BYTES = 1024 * 1024
MAX_PENDING_RADIO = 10_000  # realtime beacons held for their tick


class _Stop(Exception):
    def __init__(self, code: int, why: str, end: str | None = None) -> None:
        super().__init__(why)
        self.code = code
        self.why = why
        self.end = end  # the run's end reason, when the world ended it (the policy's finish hook gets it)


MAX_RESENDS = 8  # answers to one tick (or the final report) sent again at most (a world that lost its link asks again)
REPORT_RESEND_S = 0.4  # the final report is sent again at most this often


@dataclass(frozen=True, slots=True)
class AgentConfig:
    uav: int
    run_id: str
    scenario: dict[str, Any] | None  # the resolved scenario; None: ask the run's world
    world_timeout_s: float = 60.0
    world_grace_s: float = 30.0  # how long a vanished world token may take to come back (a frozen world)
    telemetry_every: int = 5
    resume_at: int | None = None  # join a resumed run: rebuild this agent's state at the end of this tick
    restarted: bool = False  # this process replaces one of this UAV that crashed (the policy is told)


def core_from_scenario(spec: MissionSpec, uav: int, restarted: bool = False) -> AgentCore:
    """Build the agent's core from the resolved scenario (no simulator import)."""
    return AgentCore.for_mission(spec, uav, Grid.from_params(spec.params), restarted=restarted)


def read_scenario(data: Any, run_id: str | None = None, where: str = "scenario") -> MissionSpec:
    """The resolved scenario as a checked :class:`MissionSpec` (``ConfigError`` naming the field)."""
    spec = MissionSpec.from_dict(data, where)
    if run_id is not None and data.get("run_id") not in (None, run_id):
        raise ConfigError(f"{where}.run_id", f"is {data.get('run_id')!r:.70}, not this run's {run_id!r}")
    return spec


def remote_policies(spec: MissionSpec) -> MissionSpec:
    """A scenario received over Zenoh may name only built-in policies and installed plug-ins
    (entry points): a ``package.module:Class`` name would make this process import whatever
    module the sender chose. ``ConfigError`` naming the field; the scenario file
    (``--scenario``) may name any."""
    named = [*spec.policies, *(ev.policy for ev in spec.events if ev.policy), *spec.policy_options]
    for name in named:
        if ":" in name:
            raise ConfigError("scenario (from the world).policies",
                              f"names the module path {name!r:.80}: a scenario received over Zenoh may name only "
                              f"built-in policies and installed plug-ins (give this process the scenario file with "
                              f"--scenario to fly a module path)")
    return spec


def _world_zids(keys: RunKeys, tokens: list[str]) -> list[str]:
    out = []
    for key in tokens:
        p = keys.parse(key)
        if p is not None and p.kind == "alive_world" and p.zid is not None:
            out.append(p.zid)
    return sorted(set(out))


def fetch_scenario(session: zenoh.Session, run_id: str, timeout_s: float) -> dict[str, Any]:
    """The resolved scenario of run ``run_id``, asked from its world over Zenoh (the
    queryable ``…/world/scenario``), for agents and hosts on machines without a copy.

    Only the world's answer counts: the run must have exactly one world token
    ``alive/world/<zid>``, and only a reply from that Zenoh id is read (answers from any
    other process are logged and ignored). Waits up to ``timeout_s`` for the world;
    raises ``ConfigError`` when none answers or its answer is not a valid scenario of this
    run, ``RunError`` when two processes claim to be the run's world."""
    keys = RunKeys(run_id)
    deadline = time.monotonic() + timeout_s
    log.info("asking the world of run %s for the scenario (%s)", run_id, keys.world_scenario)
    ignored = 0
    while True:
        left = deadline - time.monotonic()
        replies = session.liveliness().get(keys.all_worlds_alive, timeout=max(0.1, min(left, 2.0)))
        worlds = _world_zids(keys, [str(r.ok.key_expr) for r in replies if r.ok is not None])
        if len(worlds) > 1 and left <= 0:
            raise RunError(f"two processes claim to be the world of run {run_id!r} (Zenoh ids {', '.join(worlds)}): "
                           f"refusing to take a scenario from either")
        answer: bytes | None = None
        if len(worlds) == 1:
            # every queryable's answer, unconsolidated: Zenoh would otherwise keep one answer
            # per key, and which one is not ours to leave to chance
            for reply in session.get(keys.world_scenario, target=zenoh.QueryTarget.ALL,
                                     consolidation=zenoh.ConsolidationMode.NONE, timeout=max(0.1, min(left, 2.0))):
                if reply.ok is None:
                    continue
                replier = reply.replier_id
                if replier is None or str(replier.zid) != worlds[0]:
                    ignored += 1
                    log.warning("ignored an answer on %s from %s, which is not the run's world (%s)",
                                keys.world_scenario, replier.zid if replier else "an unknown process", worlds[0])
                elif answer is None:
                    answer = reply.ok.payload.to_bytes()
            if answer is not None:
                try:
                    data = decode_json(answer, "scenario", MAX_SCENARIO_BYTES, nonfinite=True)
                except ProtocolError as exc:
                    raise ConfigError("scenario", f"the world's answer on {keys.world_scenario} is not valid: "
                                                  f"{exc}") from None
                remote_policies(read_scenario(data, run_id, "scenario (from the world)"))  # every field checked
                return dict(data)
        if time.monotonic() >= deadline:
            raise ConfigError("--scenario", f"not given, and no world of run {run_id!r} answered on "
                                            f"{keys.world_scenario} within {timeout_s:g} s"
                                            + (f" ({ignored} answers from other processes ignored)" if ignored else ""))
        time.sleep(0.2)  # no world yet, or two for a moment: it may still be starting


class _Agent:
    def __init__(self, cfg: AgentConfig, spec: MissionSpec, bus: ZenohBus) -> None:
        self.cfg = cfg
        self.spec = spec
        self.keys = RunKeys(cfg.run_id)
        self.core = core_from_scenario(spec, cfg.uav, cfg.restarted)
        self.bus = bus
        self.zid = bus.zid
        self.max_uav = spec.max_uavs - 1
        g = self.core.grid
        self.max_message = max_encoded_delta(g.nx, g.ny) + 4096 + int(spec.params.payload_cap)
        self.ticks: BoundedQueue[Received] = BoundedQueue(256, "drop_oldest", max_bytes=64 * 1024 * 1024)
        self.radio: BoundedQueue[Received] = BoundedQueue(4096, "drop_oldest", max_bytes=32 * 1024 * 1024)
        self.control: BoundedQueue[Received | LivelinessChange] = BoundedQueue(256, max_bytes=1024 * 1024)
        # (tick it is heard at, beacon), by tick and, within a tick, in order of arrival: the
        # next ticks' beacons come first, and a full room gives up its last entries (_hold)
        self.pending_radio: list[tuple[int, Beacon]] = []
        self.last_tick = -1
        self.steps = 0
        self.step_s = 0.0  # time inside AgentCore.step, for "where does a tick go"
        self.rejected = Rejections(log, who=f"uav {cfg.uav} ")
        self.integrity: dict[str, int] = {}
        self.world: str | None = None  # the Zenoh id of the world this agent flies for (its first tick's)
        self.worlds: set[str] = set()  # world tokens of the run present now
        self.started = False  # a tick of the world was answered
        self.last_command: bytes | None = None  # the answer to the last tick, as sent
        self.last_tick_payload = b""  # the last tick answered, as received
        self.resent = 0  # times the answer to the last tick was sent again
        self.stop = asyncio.Event()
        self.final_report: bytes | None = None  # sent when the world ends the run, again while it asks

    def reject(self, exc: ProtocolError | str) -> None:
        if isinstance(exc, ProtocolError):
            self.rejected.add(exc.reason, str(exc))
        else:
            self.rejected.add(exc)

    def suspect(self, what: str) -> None:
        """Something only another sender than this run's world could cause: counted, reported."""
        self.reject(what)
        if what in self.integrity or len(self.integrity) < 16:
            self.integrity[what] = self.integrity.get(what, 0) + 1

    async def claim(self) -> None:
        k, uav = self.keys, self.cfg.uav
        self.bus.subscribe(k.tick(uav), self.ticks, max_payload=64 * 1024 * 1024)
        # a radio message holds the beacons one timer delivers: up to RADIO_BATCH_BYTES of
        # them, or one beacon alone, which a world takes only in a command of max_message
        self.bus.subscribe(k.radio(uav), self.radio, max_payload=RADIO_BATCH_BYTES + self.max_message)
        self.bus.subscribe(k.world_status, self.control, max_payload=4096)  # type: ignore[arg-type]
        self.bus.watch_liveliness(k.all_worlds_alive, self.control)  # type: ignore[arg-type]
        self.cmd_pub = self.bus.publisher(k.command(uav), MSGPACK)
        self.tel_pub = self.bus.publisher(k.telemetry_agent(uav), JSON, block=False)
        # last: the world starts once it sees this token (the subscriptions are in place)
        others = await asyncio.to_thread(self.bus.claim, k.agent_alive(uav, self.zid), k.agent_alive_any(uav))
        if others:
            raise ClaimError(f"UAV {uav} of run {self.cfg.run_id} is already flown by another live process "
                             f"({others[0].rsplit('/', 1)[1]}): refusing to start a second one")

    # -- ticks -------------------------------------------------------------------------

    def _admissible(self, r: Received) -> TickMsg | None:
        try:
            m = decode_tick(r.payload, self.cfg.uav, self.max_uav)
        except ProtocolError as exc:
            self.reject(exc)
            return None
        if m.agent != self.zid:  # another process was admitted (this one was replaced, or never was)
            self.reject("tick: addressed to another process of this UAV")
            return None
        if self.world is None:  # the world this agent flies for: the first to address it
            self.world = m.world
            log.info("uav %d flies for world %s", self.cfg.uav, m.world)
        elif m.world != self.world:
            self.reject("tick: not from this agent's world")
            return None
        if m.tick > self.spec.max_ticks:
            self.reject("tick: beyond the mission's last tick")
            return None
        if m.tick == self.last_tick and r.payload == self.last_tick_payload and self.last_command is not None:
            # the world asks again (its link to the router was lost): the same answer again —
            # a few times at most (the world resends once per recovery; a replay flood is not
            # turned into a flood of answers)
            if self.resent < MAX_RESENDS:
                self.resent += 1
                self.cmd_pub.put(self.last_command)
            else:
                self.reject("tick: asked again too often")
            return None
        if m.tick <= self.last_tick:
            self.suspect("tick: a second message for a tick already seen" if m.tick == self.last_tick
                         else "tick: older than a tick already seen")
            return None
        return m

    async def tick_loop(self) -> None:
        while True:
            batch = [await self.ticks.get()]
            while not self.ticks.empty():
                batch.append(self.ticks.get_nowait())
            # a tick resent byte for byte (the world's link was lost) may arrive with the first copy
            batch = list({r.payload: r for r in batch}.values())
            taken = [(r.payload, m) for r in batch if (m := self._admissible(r)) is not None]
            if not taken:
                continue
            msgs = [m for _, m in taken]
            newest_payload, newest = max(taken, key=lambda pm: pm[1].tick)
            ticks = {m.tick for m in msgs}
            if len(ticks) < len(msgs):  # two messages for one tick in one batch
                self.suspect("tick: a second message for a tick already seen")
            inbox = [b for m in msgs for b in m.beacons]
            while not self.radio.empty():  # whichever task woke first
                self._take_radio(self.radio.get_nowait())
            if self.pending_radio:
                if newest.realtime:  # each beacon at the tick its message names, or the next one seen
                    due = bisect.bisect_right(self.pending_radio, newest.tick, key=_heard_at)
                    inbox += [b for _, b in self.pending_radio[:due]]
                    del self.pending_radio[:due]
                else:
                    for _ in self.pending_radio:
                        self.reject("radio: a beacon outside a tick in a lockstep run")
                    self.pending_radio = []
            t0 = time.perf_counter()
            try:
                cmd, beacon = self.core.step(newest.tick, Pose(newest.x, newest.y, newest.phi), inbox)
            except Exception as exc:  # the policy broke its contract or raised: this agent cannot go on
                why = str(exc) if isinstance(exc, PolicyError) else (
                    f"policy {self.core.policy_name!r} raised {type(exc).__name__}: {str(exc)[:160]}")
                raise _Stop(EXIT_POLICY, f"stopped at tick {newest.tick}: {why}") from None
            self.step_s += time.perf_counter() - t0
            self.steps += 1
            self.last_tick = newest.tick
            self.started = True
            self.last_command = encode(CommandMsg(self.cfg.uav, newest.tick, cmd.w, cmd.target_x, cmd.target_y,
                                                  self.core.map.known_cells(), beacon, self.zid))
            self.resent = 0
            self.last_tick_payload = newest_payload
            self.cmd_pub.put(self.last_command)
            if newest.tick % self.cfg.telemetry_every == 0:
                self.publish_telemetry()

    def _take_radio(self, r: Received) -> None:
        try:
            m = decode_radio(r.payload, self.cfg.uav, self.max_uav, room=MAX_PENDING_RADIO,
                             max_tick=self.spec.max_ticks)
        except ProtocolError as exc:
            self.reject(exc)
            return
        if m.world != self.world:
            self.reject("radio: not from this agent's world")
        else:
            self._hold(m.tick, m.beacons)

    def _hold(self, tick: int, beacons: tuple[Beacon, ...]) -> None:
        """Hold realtime beacons until the tick they are heard at, at most MAX_PENDING_RADIO
        of them, in the order they will be heard (a binary search places them: a flood costs
        microseconds a message). When the room is full, beacons heard sooner displace the
        ones held for the latest ticks (each counted): a sender that fills the room with
        beacons for the mission's last tick cannot keep the world's own out for the rest of
        the run, and what it holds for the next ticks is heard, and gone, at those ticks.
        Beacons heard no sooner than every one held are refused when there is no room."""
        pending = self.pending_radio
        at = bisect.bisect_right(pending, tick, key=_heard_at)  # after every beacon heard by this tick
        over = len(pending) + len(beacons) - MAX_PENDING_RADIO
        if over > 0:
            if len(pending) - at < over:  # not enough held for later ticks to give way
                self.reject(ProtocolError(f"radio: {len(beacons)} beacons, room for {MAX_PENDING_RADIO - len(pending)}",
                                          "radio: more beacons than one tick can take"))
                return
            del pending[len(pending) - over:]
            for _ in range(over):
                self.reject("radio: a held beacon displaced by one heard sooner")
        pending[at:at] = [(tick, b) for b in beacons]  # after those heard by this tick: arrival order kept

    async def radio_loop(self) -> None:
        while True:
            self._take_radio(await self.radio.get())

    # -- the world ------------------------------------------------------------------------

    def _world_token(self, item: LivelinessChange) -> str | None:
        p = self.keys.parse(item.key)
        if p is None or p.kind != "alive_world":
            self.reject("liveliness: not a world token of this run")
            return None
        return p.zid

    async def control_loop(self) -> None:
        """The run's world tokens and status. Until the first tick binds this agent to its
        world, it waits up to ``world_timeout`` for one, and leaves when every world token of
        the run is gone (a world that gave up before it flew, a refused second world)."""
        item: Received | LivelinessChange | None = None
        try:
            async with asyncio.timeout(self.cfg.world_timeout_s):
                while self.world is None:
                    item = await self.control.get()
                    if self.world is None:
                        await self._control(item)
                        item = None
        except TimeoutError:
            if self.world is None:
                raise _Stop(EXIT_NO_WORLD, f"no world of run {self.cfg.run_id!r} flew this UAV "
                                           f"within {self.cfg.world_timeout_s:g} s") from None
        if item is not None:  # it came after the first tick bound this agent: handled without that timeout
            await self._control(item)
        while True:
            await self._control(await self.control.get())

    async def _control(self, item: Received | LivelinessChange) -> None:
        if not isinstance(item, LivelinessChange):
            self._status(item)
            return
        zid = self._world_token(item)
        if zid is None:
            return
        if item.alive:
            self.worlds.add(zid)
            if self.world is not None and zid != self.world:
                self.reject("liveliness: a second world token for this run")
            return
        self.worlds.discard(zid)
        if zid == self.world:
            await self._world_lost()
        elif self.world is None and not self.worlds:
            await self._no_world_left()

    async def _no_world_left(self) -> None:
        """Not flying yet and no world token left: wait a grace for one, else leave."""
        try:
            async with asyncio.timeout(self.cfg.world_grace_s):
                while not self.worlds and self.world is None:
                    item = await self.control.get()
                    if isinstance(item, LivelinessChange):
                        zid = self._world_token(item)
                        if zid is not None and item.alive:
                            self.worlds.add(zid)
                    else:
                        self._status(item)
        except TimeoutError:
            raise _Stop(EXIT_NO_WORLD, "the run's world left before it flew this UAV") from None

    def _world_status(self, item: Received) -> StatusMsg | None:
        """A status from this agent's world that says more than "ready"; anything else is
        None (malformed or from another world: counted)."""
        try:
            st = decode_status(item.payload)
        except ProtocolError as exc:
            self.reject(exc)
            return None
        if st.state == "ready":
            return None  # informational, from any world: ticks follow
        if self.world is None:  # which world sent it is known only from the first tick
            self.reject("status: ended before this agent's first tick")
            return None
        if st.world != self.world:
            self.reject("status: not from this agent's world")
            return None
        return st

    def _status(self, item: Received) -> None:
        st = self._world_status(item)
        if st is not None and st.state == "ended":
            if st.tick < self.last_tick:  # the world ends at or after the last tick it sent
                self.reject("status: ended at a tick older than one already seen")
                return
            raise _Stop(EXIT_OK, f"mission over at tick {st.tick}: {st.reason}", st.reason)

    async def _world_lost(self) -> None:
        """The world's token vanished. Either the world is gone, or this agent lost its
        router (it was frozen past its lease, or the network broke) and sees every remote
        token vanish: then wait for Zenoh to reconnect and the token to come back. A short
        grace even when connected covers the race between the two notifications."""
        connected = self.bus.connected()
        wait = self.cfg.world_grace_s if connected else self.cfg.world_timeout_s
        if not connected:
            log.warning("uav %d lost its router; waiting up to %g s to reconnect", self.cfg.uav, wait)
        try:
            async with asyncio.timeout(wait):
                while True:
                    item = await self.control.get()
                    if isinstance(item, LivelinessChange):
                        zid = self._world_token(item)
                        if zid is not None and item.alive:
                            self.worlds.add(zid)
                            if zid == self.world:
                                log.info("uav %d: the world is back", self.cfg.uav)
                                return
                    else:
                        self._status(item)
        except TimeoutError:
            why = "its liveliness token vanished" if connected else f"no router within {wait:g} s"
            raise _Stop(EXIT_WORLD_GONE, f"the world is gone ({why})") from None

    async def stopper(self) -> None:
        await self.stop.wait()
        raise _Stop(EXIT_OK, "stopped by signal")

    # -- telemetry and the final report ---------------------------------------------------

    def telemetry(self) -> dict[str, Any]:
        s = self.core.stats
        reasons = self.rejected.as_dict()
        for r, n in s.rejected_reasons.items():
            key = f"beacon: {r}"
            if key in reasons or len(reasons) < 48:
                reasons[key] = reasons.get(key, 0) + n
        return {
            "uav": self.cfg.uav, "zid": self.zid, "tick": self.last_tick,
            "neighbours": [n.uav for n in self.core.neighbours(max(self.last_tick, 0))],
            "known": round(self.core.map.known_fraction(), 6), "digest": self.core.map.digest(),
            "beacons_heard": s.beacons_heard, "beacons_rejected": s.beacons_rejected,
            "messages_rejected": self.rejected.total, "rejected_reasons": reasons,
            "integrity": dict(self.integrity),
            "keyframes_sent": s.keyframes_sent, "keyframes_heard": s.keyframes_heard,
            "resync_requests": s.resync_requests, "bytes_sent": s.bytes_sent,
            "queue_dropped": self.ticks.dropped + self.radio.dropped + self.ticks.oversized + self.radio.oversized,
            "steps": self.steps, "step_ms_mean": round(1000 * self.step_s / max(self.steps, 1), 4),
        }

    def publish_telemetry(self) -> None:
        self.tel_pub.put(json.dumps(self.telemetry()).encode())

    def report(self) -> None:
        m, s = self.core.map, self.core.stats
        blob = encode_delta(m.full(), m.nx, m.ny)
        ages = list(s.neighbour_ages)
        while ages and ages[-1] == 0:
            ages.pop()
        self.final_report = encode(ReportMsg(self.cfg.uav, max(self.last_tick, 0), m.digest(), blob, self.zid,
                                             tuple(ages), s.neighbour_age_sum))
        self.bus.put(self.keys.report(self.cfg.uav), self.final_report, MSGPACK)
        self.publish_telemetry()

    async def linger(self, stop: asyncio.Event) -> None:
        """After the final report, stay until the world is done with the run: its token
        goes, or ``world_grace_s`` passes, or a signal comes. Zenoh drops what a session
        has not sent yet when it closes, and a hundred agents ending at once on two cores
        closed before theirs went out; the world says "ended" again while any report is
        missing, and each time this agent sends the same report bytes again."""
        async def wait_world() -> None:
            resent, last = 0, time.monotonic()
            while True:
                item = await self.control.get()
                if isinstance(item, LivelinessChange):
                    if self._world_token(item) == self.world and not item.alive:
                        return
                    continue
                st = self._world_status(item)
                now = time.monotonic()  # a flood of forged "ended" gets at most MAX_RESENDS reports
                if st is not None and st.state == "ended" and self.final_report is not None \
                        and resent < MAX_RESENDS and now - last >= REPORT_RESEND_S:
                    resent, last = resent + 1, now
                    self.bus.put(self.keys.report(self.cfg.uav), self.final_report, MSGPACK)

        waits = {asyncio.ensure_future(wait_world()), asyncio.ensure_future(stop.wait())}
        try:
            await asyncio.wait(waits, timeout=self.cfg.world_grace_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
            await asyncio.gather(*waits, return_exceptions=True)


def _heard_at(held: tuple[int, Beacon]) -> int:
    return held[0]


async def run_agent(cfg: AgentConfig, zconf: zenoh.Config) -> int:
    """Run one agent until the mission ends; returns its exit status (module docstring)."""
    loop = asyncio.get_running_loop()
    signals = install_stop_signals(loop)
    stop, halt = signals.stop, signals.halt  # halt: the same signal, for a rebuild in a thread
    bus = ZenohBus(zconf)
    code = EXIT_OK
    ended_by_world = False
    agent: _Agent | None = None
    try:
        data = cfg.scenario
        if data is None:  # ask the run's world; a signal meanwhile ends the wait
            fetch = asyncio.ensure_future(asyncio.to_thread(fetch_scenario, bus.session, cfg.run_id,
                                                            cfg.world_timeout_s))
            stopped = asyncio.ensure_future(stop.wait())
            await asyncio.wait({fetch, stopped}, return_when=asyncio.FIRST_COMPLETED)
            if not fetch.done():
                stopped.cancel()
                # the thread is still in a Zenoh call, which fails once the session is closed
                # below: that error is the interruption's, not one to report
                fetch.add_done_callback(lambda f: f.cancelled() or f.exception())
                print(f"antiflock agent {cfg.uav}: interrupted (while asking the world for the scenario)",
                      file=sys.stderr)
                return EXIT_SIGNAL
            stopped.cancel()
            data = fetch.result()
        spec = read_scenario(data, cfg.run_id)
        if not 0 <= cfg.uav < spec.max_uavs:
            raise ConfigError("--id", f"must be in [0, {spec.max_uavs}), got {cfg.uav}")
        agent = _Agent(cfg, spec, bus)
        agent.stop = stop
        if cfg.resume_at is not None:  # before the token: the world waits for it, not for the rebuild
            from sim_world.checkpoint import rebuild_core  # the one place the agent flies the whole run

            log.info("uav %d rebuilding its state at tick %d", cfg.uav, cfg.resume_at)
            try:
                agent.core = await asyncio.to_thread(rebuild_core, spec, cfg.uav, cfg.resume_at, halt.is_set)
            except Interrupted:
                print(f"antiflock agent {cfg.uav}: interrupted (while rebuilding its state)", file=sys.stderr)
                return EXIT_SIGNAL
            agent.last_tick = cfg.resume_at
            log.info("uav %d rebuilt its state at tick %d", cfg.uav, cfg.resume_at)
        await agent.claim()
        log.info("uav %d ready on run %s (process %s)", cfg.uav, cfg.run_id, agent.zid)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(agent.tick_loop())
                tg.create_task(agent.radio_loop())
                tg.create_task(agent.control_loop())
                tg.create_task(agent.stopper())
        except* _Stop as group:
            first = group.exceptions[0]
            assert isinstance(first, _Stop)
            code = first.code
            ended_by_world = first.end is not None
            (log.info if code == EXIT_OK else log.error)("uav %d: %s", cfg.uav, first.why)
            if code != EXIT_OK:
                print(f"antiflock agent {cfg.uav}: {first.why}", file=sys.stderr)
            if code != EXIT_POLICY:
                failed = agent.core.finish(first.end or first.why)
                if failed:
                    log.error("uav %d: %s", cfg.uav, failed)
                    print(f"antiflock agent {cfg.uav}: {failed}", file=sys.stderr)
        if code != EXIT_CLAIMED:
            with contextlib.suppress(Exception):  # best effort: the world may be gone
                agent.report()
            if code == EXIT_OK and ended_by_world:
                await agent.linger(stop)
    finally:
        remove_stop_signals(loop)
        bus.close()
    return code
