"""The sans-I/O agent: one UAV's whole decision cycle as a pure state machine.

``AgentCore.step(tick, pose, inbox) -> (Command, Beacon)`` is everything an agent
does per tick (docs/protocol.md, Lifecycle): merge the delivered beacons (eq. 3),
update the neighbour table from them, mark its own sensor disk (eq. 2), run the
policy (any class written on :mod:`antiflock_agents.api`), pass its turn rate through the
safety filter when ``params.safe``, and compose its broadcast (the policy's custom payload
included). The Zenoh agent process and the single-process engine both drive this class,
which is why they agree tick for tick.

The policy's contract is checked here, every tick: ``decide`` must return a
:class:`~antiflock_agents.api.Decision` with finite numbers (else :class:`PolicyError`);
a payload that cannot be sent (over ``params.payload_cap``, not msgpack-able, non-finite)
is dropped and counted in ``stats.payloads_refused`` and ``stats.rejected_reasons``
(``own payload: …``); a received payload that fails the same checks reaches the policy as
None and is counted (``payload: …``).

Map synchronisation (delta-state CRDT with resync)
--------------------------------------------------
Each beacon carries ``delta_since(version at the previous beacon)``, so a receiver
that has seen a peer's keyframe (its full map) and every later ``seq`` holds a map
≥ that peer's map as of the last beacon. The receiver tracks, per peer, the last
``seq`` it can vouch for. A peer first heard mid-stream, or a gap in its ``seq``
(a lost beacon), puts the peer in the receiver's ``resync`` list; a UAV that finds
its own id in a heard ``resync`` list sends a keyframe next. A request is repeated
only after a round trip (estimated from the beacon's send tick) has passed without
the keyframe, so a lossy link keeps asking, a good one asks once. Deltas from a
peer that is not in sync are still merged: merging is always safe.

Bound (no loss, one-tick latency): a newly heard peer is in sync three ticks after
first contact; information then spreads one hop per tick, so a connected group of
diameter D hops agrees within D + 3 ticks of the last change.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

# numpy 2 loads numpy.random on first use: 9–10 ms of CPU. Loaded here, with the agent, it is
# part of start-up; left lazy, it fell in the first tick's step (the policy's generator),
# where 50 agents doing it at once on 2 cores missed the 200 ms of a realtime tick 0.
import numpy.random

from .api import Context, Decision, Neighbour, Observation, steer, steer_to
from .beacon import Beacon
from .coverage import CoverageMap, Delta, DeltaDecoder, encode_delta
from .errors import ConfigError, DeltaDecodeError, PolicyError, ProtocolError
from .geometry import Grid, Obstacle
from .params import Params
from .policy import check_options, load_policy
from .safety import SafetyFilter
from .wire import AGE_OVERFLOW, decode_payload, encode_payload

if TYPE_CHECKING:
    from .mission import MissionSpec

__all__ = ["AgentCore", "AgentStats", "Command", "Pose", "agent_rng", "check_policies"]


@dataclass(frozen=True, slots=True)
class Pose:
    x: float
    y: float
    phi: float


@dataclass(frozen=True, slots=True)
class Command:
    """What the agent answers with: the turn rate flown, the target recorded, the committed
    escape circle (safe flight)."""

    w: float
    target_x: float
    target_y: float
    side: int = 0


def agent_rng(seed: int, uav: int) -> np.random.Generator:
    """The agent's own random stream: independent of the swarm size and of other UAVs."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(1, uav)))


@dataclass(slots=True)
class _Peer:
    x: float
    y: float
    phi: float
    sent_tick: int
    heard_tick: int
    w: float = 0.0
    side: int = 0
    payload: Any = None  # the decoded custom payload of its newest beacon
    synced_seq: int | None = None  # last seq whose content we hold, None = not in sync
    asked_tick: int | None = None  # when we last asked for a keyframe


@dataclass(slots=True)
class AgentStats:
    beacons_heard: int = 0
    beacons_rejected: int = 0
    keyframes_sent: int = 0
    keyframes_heard: int = 0
    resync_requests: int = 0
    bytes_sent: int = 0
    payloads_refused: int = 0  # own payloads that could not be sent
    rejected_reasons: dict[str, int] = field(default_factory=dict)
    # ages (ticks since sent) of the neighbour poses each decision was given (Observation.neighbours):
    # counts of ages 0 … AGE_OVERFLOW − 1, then one bin of older ones; and the exact sum of the ages
    neighbour_ages: list[int] = field(default_factory=lambda: [0] * (AGE_OVERFLOW + 1))
    neighbour_age_sum: int = 0


BOUND = 1e9  # the largest coordinate a message carries (wire: target_x, target_y)


def _number(v: Any, bound: float = math.inf) -> float | None:
    """``v`` as a float if it is a real number (Python's or numpy's, not a bool) that is
    finite and within ``bound``; else None."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
        return None
    try:
        f = float(v)
    except (OverflowError, ValueError, TypeError):
        return None
    return f if math.isfinite(f) and abs(f) <= bound else None


class AgentCore:
    """One UAV's agent. ``policy``: a policy name (:func:`~antiflock_agents.policy.load_policy`),
    a policy class, or an instance; ``options`` its options (checked against its defaults);
    ``swarm`` the UAVs the mission starts with; ``restarted``: this core replaces one that
    crashed (the policy is told so at ``start``)."""

    def __init__(self, uav: int, params: Params, grid: Grid, obstacles: Sequence[Obstacle],
                 policy: str | type | Any = "antiflock", seed: int = 0, *,
                 options: Mapping[str, Any] | None = None, swarm: int = 1, restarted: bool = False,
                 decoder: DeltaDecoder | None = None) -> None:
        self.uav = uav
        self.params = params
        self.grid = grid
        self.obstacles = tuple(obstacles)
        self.map = CoverageMap(grid.nx, grid.ny)
        # cores of one process may share a decoder: a beacon heard by many is decoded once
        self._decoder = decoder if decoder is not None else DeltaDecoder(grid.nx, grid.ny, capacity=256)
        if isinstance(policy, str):
            cls: type = load_policy(policy)
            name = policy
        else:
            cls = policy if isinstance(policy, type) else type(policy)
            name = getattr(cls, "name", "") or cls.__name__
        self.policy_name = name
        self.options = check_options(name, cls, options)
        if isinstance(policy, (str, type)):
            try:
                self.policy: Any = cls()
            except Exception as exc:  # the plug-in's own constructor
                raise ConfigError("policy", f"policy {name!r}: {cls.__name__}() failed (a policy is built without "
                                            f"arguments): {type(exc).__name__}: {str(exc)[:160]}") from None
        else:
            self.policy = policy
        self._seed = seed
        self._swarm = swarm
        self._restarted = restarted
        self.started = False
        self.safety = SafetyFilter(params, self.obstacles) if params.safe else None
        self._cap = int(params.payload_cap)
        self.peers: dict[int, _Peer] = {}
        self.seq = 0
        self._sent_version = 0
        self._keyframe_due = False
        self._hold = max(1, round(params.neighbour_hold / params.T))
        self._safe_hold = max(self._hold, round(params.safe_hold / params.T)) if params.safe else self._hold
        self._forget = max(1, round(params.peer_forget / params.T))
        self.stats = AgentStats()

    @classmethod
    def for_mission(cls, spec: MissionSpec, uav: int, grid: Grid | None = None, *,
                    restarted: bool = False, decoder: DeltaDecoder | None = None) -> AgentCore:
        """The core of UAV ``uav`` of a mission: its policy and options from the scenario."""
        name = spec.policy_of(uav)
        return cls(uav, spec.params, grid if grid is not None else Grid.from_params(spec.params), spec.obstacles,
                   name, spec.seed, options=spec.policy_options.get(name), swarm=spec.uavs, restarted=restarted,
                   decoder=decoder)

    # -- inbound ---------------------------------------------------------------------

    def _count(self, reason: str) -> None:
        if reason in self.stats.rejected_reasons or len(self.stats.rejected_reasons) < 32:
            self.stats.rejected_reasons[reason] = self.stats.rejected_reasons.get(reason, 0) + 1

    def _reject(self, reason: str) -> None:
        self.stats.beacons_rejected += 1
        self._count(reason)

    def receive(self, tick: int, beacon: Beacon) -> None:
        """Merge one delivered beacon. Malformed content is counted and dropped."""
        delta = self._accept(tick, beacon)
        if delta is not None:
            self.map.merge(delta)

    def _accept(self, tick: int, beacon: Beacon) -> Delta | None:
        """Check one beacon and take what it says of its sender; its map delta, to merge
        (None: nothing to merge)."""
        if beacon.sender == self.uav:
            return None
        if not beacon.tick < tick:  # a radio delay is at least one tick
            self._reject("beacon: sent at or after the tick it arrives")
            return None
        try:
            delta, newest = self._decoder.decode(beacon.delta)
        except DeltaDecodeError as exc:
            self._reject(f"delta: {exc.reason}")
            return None
        if newest > beacon.tick + 1:  # a cell seen after it was sent
            self._reject("delta: stamps after the beacon's tick")
            return None
        self.stats.beacons_heard += 1
        payload = None
        if beacon.payload:
            try:
                payload = decode_payload(beacon.payload, self._cap)
            except ProtocolError as exc:
                self._count(exc.reason)
        peer = self.peers.get(beacon.sender)
        if peer is None:
            peer = self.peers[beacon.sender] = _Peer(beacon.x, beacon.y, beacon.phi, beacon.tick, tick,
                                                     beacon.w, beacon.side, payload)
            newer = True
        else:
            newer = beacon.tick > peer.sent_tick
            if beacon.tick >= peer.sent_tick:  # a late, reordered beacon must not move it back
                peer.x, peer.y, peer.phi, peer.sent_tick = beacon.x, beacon.y, beacon.phi, beacon.tick
                peer.w, peer.side, peer.payload = beacon.w, beacon.side, payload
        peer.heard_tick = tick
        if beacon.keyframe:
            self.stats.keyframes_heard += 1
            peer.synced_seq = beacon.seq
        elif peer.synced_seq is not None:
            if beacon.seq == peer.synced_seq + 1:
                peer.synced_seq = beacon.seq
            elif beacon.seq > peer.synced_seq + 1 or (newer and beacon.seq < peer.synced_seq):
                peer.synced_seq = None  # a gap, or the peer restarted: ask again
        if self.uav in beacon.resync:
            self._keyframe_due = True
        return delta

    # -- one tick ------------------------------------------------------------------------

    def neighbours(self, tick: int) -> tuple[Neighbour, ...]:
        """N_i as heard: peers whose beacon arrived within the hold time, in id order."""
        return self._views(tick, None, self._hold)

    def silent_neighbours(self, tick: int) -> tuple[Neighbour, ...]:
        """Safe policy: peers silent for at least the hold time but less than ``safe_hold``
        (the safety filter keeps them, their margin growing with the age of their pose)."""
        return self._views(tick, self._hold, self._safe_hold)

    def _views(self, tick: int, lo: int | None, hi: int) -> tuple[Neighbour, ...]:
        """Peers last heard fewer than ``hi`` (and at least ``lo``) ticks ago, in id order."""
        return tuple(Neighbour(j, p.x, p.y, p.phi, tick - p.sent_tick, p.w, p.side, p.payload)
                     for j, p in sorted(self.peers.items())
                     if (lo is None or lo <= tick - p.heard_tick) and tick - p.heard_tick < hi)

    def step(self, tick: int, pose: Pose, inbox: Iterable[Beacon] = ()) -> tuple[Command, Beacon]:
        deltas = []
        for b in sorted(inbox, key=lambda b: (b.sender, b.seq)):
            d = self._accept(tick, b)
            if d is not None:
                deltas.append(d)
        self.map.merge_many(deltas)
        for j in [j for j, p in self.peers.items() if tick - p.heard_tick > self._forget]:
            del self.peers[j]
        self.map.mark(self.grid.disk_indices(pose.x, pose.y, self.params.Rs), tick + 1)
        if not self.started:
            self.started = True
            start = getattr(self.policy, "start", None)
            if start is not None:
                start(Context(self.uav, self.params, self.grid, self.obstacles, agent_rng(self._seed, self.uav),
                              self.options, self._swarm, tick, self._restarted))
        silent = self.silent_neighbours(tick) if self._safe_hold > self._hold else ()
        neighbours = self.neighbours(tick)
        if neighbours:
            self._count_ages(neighbours)
        # read-only for good: a view of a read-only buffer cannot be made writeable again
        coverage = np.frombuffer(self.map.stamps.data.toreadonly(), dtype=self.map.stamps.dtype)
        decision = self.policy.decide(Observation(tick, tick * self.params.T, pose.x, pose.y, pose.phi, neighbours,
                                                  coverage, silent))
        cmd = self._command(tick, pose, decision, neighbours + silent)
        return cmd, self._compose(tick, pose, cmd, self._payload(decision.payload))

    def _count_ages(self, neighbours: tuple[Neighbour, ...]) -> None:
        """Add the ages of the poses a decision is given to ``stats`` (a tick stepped back
        in a test would give a negative age: counted as 0)."""
        hist, total = self.stats.neighbour_ages, 0
        for n in neighbours:
            a = n.age_ticks if n.age_ticks > 0 else 0
            hist[a if a < AGE_OVERFLOW else AGE_OVERFLOW] += 1
            total += a
        self.stats.neighbour_age_sum += total

    def finish(self, reason: str) -> str | None:
        """The run ended for this UAV: the policy's ``finish`` hook, once. An error of the
        hook is returned as one line (the run's record is kept whatever it does)."""
        finish = getattr(self.policy, "finish", None)
        if self.started and finish is not None:
            self.started = False
            try:
                finish(reason)
            except Exception as exc:
                return f"policy {self.policy_name!r}: finish() failed: {type(exc).__name__}: {str(exc)[:160]}"
        return None

    def _command(self, tick: int, pose: Pose, d: Any, heard: tuple[Neighbour, ...]) -> Command:
        """The policy's decision as the turn rate flown (the control law for a heading or a
        target; the safety filter when ``params.safe``), checked."""
        p, who = self.params, f"policy {self.policy_name!r}"
        if type(d) is not Decision:
            raise PolicyError(f"{who}: decide() returned {type(d).__name__}, not a Decision")
        xy: tuple[float, float] | None = None
        if d.target is not None:
            try:
                a, b = (_number(c, BOUND) for c in d.target)
            except (TypeError, ValueError):
                a = b = None
            if a is None or b is None:
                raise PolicyError(f"{who}: Decision.target must be a pair of finite numbers within ±{BOUND:g} m, "
                                  f"got {d.target!r:.60}")
            xy = (a, b)
        if d.w is not None:
            w0 = _number(d.w)
            if w0 is None:
                raise PolicyError(f"{who}: Decision.w must be a finite number, got {d.w!r:.40}")
            w = max(-p.w_max, min(p.w_max, w0))
        elif d.heading is not None:
            h = _number(d.heading, 1e6)
            if h is None:
                raise PolicyError(f"{who}: Decision.heading must be a finite number (rad), got {d.heading!r:.40}")
            w = steer(p, pose.phi, h)
        elif xy is not None:
            w = steer_to(p, pose.x, pose.y, pose.phi, xy[0], xy[1])
        else:
            raise PolicyError(f"{who}: the Decision steers by none of w, heading or target")
        tx, ty = xy if xy is not None else (pose.x, pose.y)
        if self.safety is not None:
            w = self.safety.filter(pose.x, pose.y, pose.phi, w, heard, tick)
            return Command(w, tx, ty, self.safety.side)
        return Command(w, tx, ty)

    def _payload(self, value: Any) -> bytes:
        if value is None:
            return b""
        try:
            return encode_payload(value, self._cap)
        except ProtocolError as exc:
            self.stats.payloads_refused += 1
            self._count(f"own {exc.reason}")
            return b""

    def _compose(self, tick: int, pose: Pose, cmd: Command, payload: bytes = b"") -> Beacon:
        self.seq += 1
        keyframe = self._keyframe_due or self.seq == 1
        delta = self.map.full() if keyframe else self.map.delta_since(self._sent_version)
        self._sent_version = self.map.version
        self._keyframe_due = False
        resync = []
        for j, p in sorted(self.peers.items()):
            if p.synced_seq is not None or tick - p.heard_tick >= self._hold:
                continue
            rtt = 2 * max(1, tick - p.sent_tick) + 1
            if p.asked_tick is None or tick - p.asked_tick >= rtt:
                p.asked_tick = tick
                resync.append(j)
        self.stats.resync_requests += len(resync)
        data = encode_delta(delta, self.grid.nx, self.grid.ny)
        self.stats.bytes_sent += len(data) + len(payload)
        if keyframe:
            self.stats.keyframes_sent += 1
        return Beacon(self.uav, tick, pose.x, pose.y, pose.phi, self.seq, keyframe, tuple(resync), data,
                      cmd.w, cmd.side, payload)


def check_policies(spec: MissionSpec) -> None:
    """Every policy a mission names (its UAVs' and its spawns'), checked before a run: the
    class loads, takes its options from the scenario, and answers a first tick (a UAV at
    the area's centre, nothing heard) with a valid Decision. One ``ConfigError`` naming the
    policy and the problem."""
    names = {spec.policy_of(i): i for i in reversed(range(spec.max_uavs))}
    origin: dict[str, str] = {}
    for i, ev in enumerate(spec.events):
        if ev.kind == "spawn" and ev.policy:
            origin.setdefault(ev.policy, f"events[{i}].policy")
    if len(spec.policies) > 1:
        for i, name in reversed(list(enumerate(spec.policies))):
            if name != spec.policies[0] or i == 0:
                origin[name] = f"policies.{i}"
    origin[spec.policies[0]] = "policy"
    unused = set(spec.policy_options) - set(names)
    if unused:
        name = sorted(unused)[0]
        raise ConfigError(f"policy.{name}", f"options for a policy no UAV of this mission flies "
                                            f"(it flies {', '.join(sorted(names))})")
    grid = Grid.from_params(spec.params)
    for name, uav in names.items():
        field_ = origin.get(name, "policy")
        p = spec.params
        try:
            core = AgentCore.for_mission(spec, uav, grid)
            core.step(0, Pose(p.area_w / 2, p.area_h / 2, 0.0))
        except ConfigError as exc:
            raise ConfigError(field_ if exc.field == "policy" else exc.field, exc.reason) from None
        except PolicyError as exc:
            raise ConfigError(field_, str(exc)) from None
        except Exception as exc:  # the policy's own bug, named before the run starts
            raise ConfigError(field_, f"policy {name!r} failed its first decision: {type(exc).__name__}: "
                                      f"{str(exc)[:200]}") from None
