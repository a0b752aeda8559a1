"""The agent process: one UAV as one asyncio program over Zenoh.

Structure: a single ``asyncio.TaskGroup`` holding four tasks — the tick loop, the
realtime radio inbox, a watcher of the world's liveliness and status, and a stopper
that ends the group on SIGTERM/SIGINT or when the world says the mission is over.
The decision logic is :class:`AgentCore` (sans-I/O); this module only moves bytes.

Ticks: the world sends ``TickMsg`` (pose + delivered beacons). If several are queued
(the agent was frozen or slow), beacons of all of them are merged and only the newest
tick is answered — a late answer would be useless to the world anyway.

Exit status: 0 after the world's "ended" or a signal; 3 when the world disappears
(liveliness lost, and not back within ``world_grace_s``) mid-mission; 4 when no world
appears within ``world_timeout``. An agent that lost its router (frozen past its lease)
sees the world's token vanish too: it waits up to ``world_timeout`` for Zenoh to
reconnect instead of leaving.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from .beacon import Beacon
from .bus import BoundedQueue, LivelinessChange, Received, ZenohBus
from .core import AgentCore, Pose
from .coverage import encode_delta
from .errors import ProtocolError
from .geometry import Grid, obstacle_from_dict
from .keys import RunKeys
from .params import Params
from .wire import (
    JSON,
    MSGPACK,
    CommandMsg,
    ReportMsg,
    TickMsg,
    decode_radio,
    decode_status,
    decode_tick,
    encode,
)

__all__ = ["EXIT_NO_WORLD", "EXIT_OK", "EXIT_WORLD_GONE", "AgentConfig", "core_from_scenario", "fetch_scenario",
           "run_agent"]

log = logging.getLogger("antiflock.agent")
EXIT_OK, EXIT_WORLD_GONE, EXIT_NO_WORLD = 0, 3, 4


class _Stop(Exception):
    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code
        self.why = why


@dataclass(frozen=True, slots=True)
class AgentConfig:
    uav: int
    run_id: str
    scenario: dict[str, Any]
    world_timeout_s: float = 60.0
    world_grace_s: float = 1.0  # how long a vanished world token may take to come back
    telemetry_every: int = 5


def core_from_scenario(scenario: dict[str, Any], uav: int) -> AgentCore:
    """Build the agent's core from the resolved scenario (no simulator import)."""
    params = Params(**scenario["params"])
    grid = Grid.from_params(params)
    obstacles = [obstacle_from_dict(o) for o in scenario.get("obstacles", [])]
    policies = scenario.get("policies", ["antiflock"])
    policy = policies[0] if len(policies) == 1 or uav >= len(policies) else policies[uav]
    for ev in scenario.get("events", []):  # a spawned UAV may bring its own policy
        if ev.get("kind") == "spawn" and ev.get("uav") == uav and ev.get("policy"):
            policy = ev["policy"]
    return AgentCore(uav, params, grid, obstacles, policy, int(scenario["seed"]))


class _Agent:
    def __init__(self, cfg: AgentConfig, bus: ZenohBus) -> None:
        self.cfg = cfg
        self.keys = RunKeys(cfg.run_id)
        self.core = core_from_scenario(cfg.scenario, cfg.uav)
        self.bus = bus
        self.ticks: BoundedQueue[Received] = BoundedQueue(256, "drop_oldest")
        self.radio: BoundedQueue[Received] = BoundedQueue(4096, "drop_oldest")
        self.control: BoundedQueue[Received | LivelinessChange] = BoundedQueue(64)
        self.pending_radio: list[Beacon] = []
        self.last_tick = -1
        self.steps = 0
        self.step_s = 0.0  # time inside AgentCore.step, for "where does a tick go"
        self.rejected: dict[str, int] = {}
        self.stop = asyncio.Event()
        self.exit: _Stop | None = None

    def reject(self, where: str, exc: Exception) -> None:
        reason = f"{where}: {exc}"
        n = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        if n == 1 or n % 100 == 0:
            log.warning("uav %d dropped a malformed message (%s), %d so far", self.cfg.uav, reason, n)

    def declare(self) -> None:
        k, uav = self.keys, self.cfg.uav
        self.bus.subscribe(k.tick(uav), self.ticks)
        self.bus.subscribe(k.radio(uav), self.radio)
        self.bus.subscribe(k.world_status, self.control)  # type: ignore[arg-type]
        self.bus.watch_liveliness(k.world_alive, self.control)  # type: ignore[arg-type]
        self.cmd_pub = self.bus.publisher(k.command(uav), MSGPACK)
        self.tel_pub = self.bus.publisher(k.telemetry_agent(uav), JSON, block=False)
        self.bus.token(k.agent_alive(uav))  # last: the world starts once it sees this

    async def tick_loop(self) -> None:
        while True:
            batch = [await self.ticks.get()]
            while not self.ticks.empty():
                batch.append(self.ticks.get_nowait())
            msgs: list[TickMsg] = []
            for r in batch:
                try:
                    msgs.append(decode_tick(r.payload, self.cfg.uav))
                except ProtocolError as exc:
                    self.reject("tick", exc)
            msgs = [m for m in msgs if m.tick > self.last_tick]
            if not msgs:
                continue
            newest = max(msgs, key=lambda m: m.tick)
            inbox = [b for m in msgs for b in m.beacons] + self.pending_radio
            self.pending_radio = []
            t0 = time.perf_counter()
            cmd, beacon = self.core.step(newest.tick, Pose(newest.x, newest.y, newest.phi), inbox)
            self.step_s += time.perf_counter() - t0
            self.steps += 1
            self.last_tick = newest.tick
            self.cmd_pub.put(encode(CommandMsg(self.cfg.uav, newest.tick, cmd.w, cmd.target_x, cmd.target_y,
                                                self.core.map.known_cells(), beacon)))
            if newest.tick % self.cfg.telemetry_every == 0:
                self.publish_telemetry()

    async def radio_loop(self) -> None:
        while True:
            r = await self.radio.get()
            try:
                self.pending_radio.append(decode_radio(r.payload, self.cfg.uav).beacon)
            except ProtocolError as exc:
                self.reject("radio", exc)

    async def control_loop(self) -> None:
        seen_world = False
        try:
            async with asyncio.timeout(self.cfg.world_timeout_s):
                while not seen_world:
                    item = await self.control.get()
                    if isinstance(item, LivelinessChange):
                        seen_world = item.alive
        except TimeoutError:
            raise _Stop(EXIT_NO_WORLD, f"no world appeared on run {self.cfg.run_id!r} "
                                       f"within {self.cfg.world_timeout_s:g} s") from None
        while True:
            item = await self.control.get()
            if isinstance(item, LivelinessChange):
                if not item.alive:
                    await self._world_lost()
                continue
            self._status(item)

    def _status(self, item: Received) -> None:
        try:
            st = decode_status(item.payload)
        except ProtocolError as exc:
            self.reject("status", exc)
            return
        if st.state == "ended":
            raise _Stop(EXIT_OK, f"mission over at tick {st.tick}: {st.reason}")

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
                        if item.alive:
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

    def telemetry(self) -> dict[str, Any]:
        s = self.core.stats
        return {
            "uav": self.cfg.uav, "tick": self.last_tick,
            "neighbours": [n.uav for n in self.core.neighbours(max(self.last_tick, 0))],
            "known": round(self.core.map.known_fraction(), 6), "digest": self.core.map.digest(),
            "beacons_heard": s.beacons_heard, "beacons_rejected": s.beacons_rejected,
            "messages_rejected": sum(self.rejected.values()), "rejected_reasons": self.rejected,
            "keyframes_sent": s.keyframes_sent, "keyframes_heard": s.keyframes_heard,
            "resync_requests": s.resync_requests, "bytes_sent": s.bytes_sent,
            "queue_dropped": self.ticks.dropped + self.radio.dropped,
            "steps": self.steps, "step_ms_mean": round(1000 * self.step_s / max(self.steps, 1), 4),
        }

    def publish_telemetry(self) -> None:
        self.tel_pub.put(json.dumps(self.telemetry()).encode())

    def report(self) -> None:
        m = self.core.map
        blob = encode_delta(m.full(), m.nx, m.ny)
        self.bus.put(self.keys.report(self.cfg.uav),
                     encode(ReportMsg(self.cfg.uav, max(self.last_tick, 0), m.digest(), blob)), MSGPACK)
        self.publish_telemetry()


def fetch_scenario(zconf: zenoh.Config, run_id: str, timeout_s: float) -> dict[str, Any]:
    """The resolved scenario of run ``run_id``, asked from its world over Zenoh (key
    ``…/world/scenario``): for agents and hosts on machines without a copy of the file.
    Waits up to ``timeout_s`` for the world to answer; raises ``ConfigError`` naming what
    is wrong (no world, or an answer that is not this run's scenario)."""
    from .bus import open_session
    from .errors import ConfigError

    key = RunKeys(run_id).world_scenario
    deadline = time.monotonic() + timeout_s
    session = open_session(zconf)
    log.info("asking the world of run %s for the scenario (%s)", run_id, key)
    try:
        while True:
            left = deadline - time.monotonic()
            for reply in session.get(key, timeout=max(0.1, min(left, 2.0))):
                if reply.ok is None:
                    continue
                try:
                    data = json.loads(reply.ok.payload.to_bytes())
                except ValueError as exc:
                    raise ConfigError("scenario", f"the world's answer on {key} is not JSON: {exc}") from None
                if not isinstance(data, dict) or data.get("run_id") != run_id:
                    raise ConfigError("scenario", f"the answer on {key} is not the scenario of run {run_id!r}")
                return data
            if time.monotonic() >= deadline:
                raise ConfigError("--scenario", f"not given, and no world of run {run_id!r} answered on {key} "
                                                f"within {timeout_s:g} s")
            time.sleep(0.2)  # no world yet: it may still be starting
    finally:
        session.close()


async def run_agent(cfg: AgentConfig, zconf: zenoh.Config) -> int:
    loop = asyncio.get_running_loop()
    bus = ZenohBus(zconf)
    agent = _Agent(cfg, bus)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, agent.stop.set)
    code = EXIT_OK
    try:
        agent.declare()
        log.info("uav %d ready on run %s", cfg.uav, cfg.run_id)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(agent.tick_loop())
                tg.create_task(agent.radio_loop())
                tg.create_task(agent.control_loop())
                tg.create_task(agent.stopper())
        except* _Stop as group:
            stop = group.exceptions[0]
            assert isinstance(stop, _Stop)
            code = stop.code
            (log.info if code == EXIT_OK else log.error)("uav %d: %s", cfg.uav, stop.why)
            if code != EXIT_OK:
                print(f"antiflock agent {cfg.uav}: {stop.why}", file=sys.stderr)
        with contextlib.suppress(Exception):  # best effort: the world may be gone
            agent.report()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        bus.close()
    return code
