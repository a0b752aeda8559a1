"""The sans-I/O agent: one UAV's whole decision cycle as a pure state machine.

``AgentCore.step(tick, pose, inbox) -> (Command, Beacon)`` is everything an agent
does per tick (docs/protocol.md, Lifecycle): merge the delivered beacons (eq. 3),
update the neighbour table from them, mark its own sensor disk (eq. 2), run the
policy, and compose its broadcast. The Zenoh agent process and the single-process
engine both drive this class, which is why they agree tick for tick.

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

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .beacon import Beacon
from .coverage import CoverageMap, decode_delta, encode_delta
from .errors import DeltaDecodeError
from .geometry import Grid, Obstacle
from .params import Params
from .policy import Command, NeighbourView, Observation, Policy, make_policy

__all__ = ["AgentCore", "AgentStats", "Pose", "agent_rng"]


@dataclass(frozen=True, slots=True)
class Pose:
    x: float
    y: float
    phi: float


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
    rejected_reasons: dict[str, int] = field(default_factory=dict)


class AgentCore:
    def __init__(self, uav: int, params: Params, grid: Grid, obstacles: Sequence[Obstacle],
                 policy: str | Policy = "antiflock", seed: int = 0) -> None:
        self.uav = uav
        self.params = params
        self.grid = grid
        self.map = CoverageMap(grid.nx, grid.ny)
        self.policy: Policy = (make_policy(policy, params, grid, obstacles, agent_rng(seed, uav))
                               if isinstance(policy, str) else policy)
        self.peers: dict[int, _Peer] = {}
        self.seq = 0
        self._sent_version = 0
        self._keyframe_due = False
        self._hold = max(1, round(params.neighbour_hold / params.T))
        self._safe_hold = max(self._hold, round(params.safe_hold / params.T)) if params.safe else self._hold
        self._forget = max(1, round(params.peer_forget / params.T))
        self.stats = AgentStats()

    # -- inbound ---------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.stats.beacons_rejected += 1
        if reason in self.stats.rejected_reasons or len(self.stats.rejected_reasons) < 32:
            self.stats.rejected_reasons[reason] = self.stats.rejected_reasons.get(reason, 0) + 1

    def receive(self, tick: int, beacon: Beacon) -> None:
        """Merge one delivered beacon. Malformed content is counted and dropped."""
        if beacon.sender == self.uav:
            return
        if not beacon.tick < tick:  # a radio delay is at least one tick
            self._reject("beacon: sent at or after the tick it arrives")
            return
        try:
            delta = decode_delta(beacon.delta, self.grid.nx, self.grid.ny)
        except DeltaDecodeError as exc:
            self._reject(f"delta: {exc.reason}")
            return
        if delta.stamps.size and int(delta.stamps.max()) > beacon.tick + 1:  # a cell seen after it was sent
            self._reject("delta: stamps after the beacon's tick")
            return
        self.stats.beacons_heard += 1
        self.map.merge(delta)
        peer = self.peers.get(beacon.sender)
        if peer is None:
            peer = self.peers[beacon.sender] = _Peer(beacon.x, beacon.y, beacon.phi, beacon.tick, tick,
                                                     beacon.w, beacon.side)
            newer = True
        else:
            newer = beacon.tick > peer.sent_tick
            if beacon.tick >= peer.sent_tick:  # a late, reordered beacon must not move it back
                peer.x, peer.y, peer.phi, peer.sent_tick = beacon.x, beacon.y, beacon.phi, beacon.tick
                peer.w, peer.side = beacon.w, beacon.side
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

    # -- one tick ------------------------------------------------------------------------

    def neighbours(self, tick: int) -> tuple[NeighbourView, ...]:
        """N_i as heard: peers whose beacon arrived within the hold time, in id order."""
        return self._views(tick, None, self._hold)

    def silent_neighbours(self, tick: int) -> tuple[NeighbourView, ...]:
        """Safe policy: peers silent for at least the hold time but less than ``safe_hold``
        (the safety filter keeps them, their margin growing with the age of their pose)."""
        return self._views(tick, self._hold, self._safe_hold)

    def _views(self, tick: int, lo: int | None, hi: int) -> tuple[NeighbourView, ...]:
        """Peers last heard fewer than ``hi`` (and at least ``lo``) ticks ago, in id order."""
        return tuple(NeighbourView(j, p.x, p.y, p.phi, tick - p.sent_tick, p.w, p.side)
                     for j, p in sorted(self.peers.items())
                     if (lo is None or lo <= tick - p.heard_tick) and tick - p.heard_tick < hi)

    def step(self, tick: int, pose: Pose, inbox: Iterable[Beacon] = ()) -> tuple[Command, Beacon]:
        for b in sorted(inbox, key=lambda b: (b.sender, b.seq)):
            self.receive(tick, b)
        for j in [j for j, p in self.peers.items() if tick - p.heard_tick > self._forget]:
            del self.peers[j]
        self.map.mark(self.grid.disk_indices(pose.x, pose.y, self.params.Rs), tick + 1)
        silent = self.silent_neighbours(tick) if self._safe_hold > self._hold else ()
        obs = Observation(tick, pose.x, pose.y, pose.phi, self.neighbours(tick), self.map.stamps, silent)
        cmd = self.policy.decide(obs)
        return cmd, self._compose(tick, pose, cmd)

    def _compose(self, tick: int, pose: Pose, cmd: Command) -> Beacon:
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
        self.stats.bytes_sent += len(data)
        if keyframe:
            self.stats.keyframes_sent += 1
        return Beacon(self.uav, tick, pose.x, pose.y, pose.phi, self.seq, keyframe, tuple(resync), data,
                      cmd.w, cmd.side)
