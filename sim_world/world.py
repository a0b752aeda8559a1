"""The world's per-tick logic, shared by the single-process engine and the world process.

``WorldSim`` owns the true poses, the radio medium, the ground truth and the recording.
An engine drives it per tick k:

1. ``deliveries = sim.deliver(k)`` — the beacons arriving at k, per receiver;
2. the agents (in-process cores, or processes over Zenoh) answer with commands;
3. ``sim.end_tick(k, answers)`` — metrics, recording, radio routing of the beacons sent
   at k, kinematics to k + 1; returns why the run ends, or None.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.beacon import Beacon
from antiflock_agents.core import Pose
from antiflock_agents.geometry import Grid

from .initial import initial_poses, world_rng
from .kinematics import step_unicycle
from .metrics import GroundTruth, TickMetrics
from .mission import MissionSpec
from .radio import RadioMedium
from .recording import RunRecorder

__all__ = ["BEACON_OVERHEAD_BYTES", "Answer", "WorldSim", "beacon_size"]

# sender, tick, pose, seq, flags on the wire (msgpack), beside the delta bytes
BEACON_OVERHEAD_BYTES = 48


def beacon_size(b: Beacon) -> int:
    return len(b.delta) + BEACON_OVERHEAD_BYTES + 2 * len(b.resync)


@dataclass(frozen=True, slots=True)
class Answer:
    w: float
    target_x: float
    target_y: float
    beacon: Beacon | None


class WorldSim:
    def __init__(self, spec: MissionSpec, out: Path | None, engine: str) -> None:
        self.spec = spec
        self.engine = engine
        p = spec.params
        self.grid = Grid.from_params(p)
        init = np.array(spec.initial, dtype=float) if spec.initial else initial_poses(p, spec.uavs, spec.seed)
        self.x, self.y, self.phi = init[:, 0].copy(), init[:, 1].copy(), init[:, 2].copy()
        self.alive = np.ones(spec.uavs, dtype=bool)  # flying and sensing
        self.failed = np.zeros(spec.uavs, dtype=bool)
        self.w = np.zeros(spec.uavs)
        self.targets = np.full((spec.uavs, 2), np.nan)
        self.truth = GroundTruth(p, self.grid, spec.obstacles, spec.uavs)
        self.radio: RadioMedium[Beacon] = RadioMedium(spec.radio, p.Rc, p.T, world_rng(spec.seed, 1))
        self.rec = RunRecorder(out, spec.to_dict() | {"engine": engine}) if out else None
        self.ticks = 0
        self.start = time.perf_counter()
        self.extra: dict[str, Any] = {}
        self.trajectory: list[np.ndarray] = []
        self.commands: list[np.ndarray] = []
        self.finished = False
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        # realtime worlds deliver radio by timers: (receiver, beacon, delay s) per reception
        self.on_route: Callable[[int, Beacon, float], None] | None = None
        if self.rec:
            self.rec.event(0, 0.0, "run_started", uavs=spec.uavs, seed=spec.seed, engine=engine)

    def pose(self, i: int) -> Pose:
        return Pose(float(self.x[i]), float(self.y[i]), float(self.phi[i]))

    def live(self) -> list[int]:
        return np.flatnonzero(self.alive).tolist()

    def deliver(self, k: int) -> dict[int, list[Beacon]]:
        """Beacons arriving at tick k; radio changes scheduled for k take effect first."""
        T = self.spec.params.T
        for t, change in self.spec.radio_changes:
            if round(t / T) == k:
                self.radio.config = replace(self.radio.config, **change)
                self.event(k, "radio_changed", **change)
        return self.radio.deliver(k)

    def event(self, k: int, kind: str, **fields: Any) -> None:
        t = k * self.spec.params.T
        if self.rec:
            self.rec.event(k, t, kind, **fields)
        if self.on_event:
            self.on_event({"tick": k, "t": round(t, 6), "event": kind, **fields})

    def fail(self, k: int, i: int, reason: str, **fields: Any) -> None:
        """A UAV is lost (its agent died). ``remove``: it stops; ``fly_on``: it keeps its last command."""
        if self.failed[i]:
            return
        self.failed[i] = True
        if self.spec.on_failure == "remove":
            self.alive[i] = False
            self.radio.forget([i])
        self.event(k, "uav_failed", uav=i, reason=reason, action=self.spec.on_failure, **fields)

    def rejoin(self, k: int, i: int) -> None:
        """A failed UAV's agent is back (restarted or thawed past its lease): it flies again."""
        if not self.failed[i]:
            return
        self.failed[i] = False
        self.alive[i] = True
        self.event(k, "uav_rejoined", uav=i)

    def end_tick(self, k: int, answers: dict[int, Answer]) -> tuple[TickMetrics, str | None]:
        spec, p = self.spec, self.spec.params
        for i, a in answers.items():
            self.w[i] = a.w
            self.targets[i] = (a.target_x, a.target_y)
        m = self.truth.update(k, self.x, self.y, self.alive)
        self.trajectory.append(np.stack([self.x, self.y, self.phi], axis=1))
        self.commands.append(self.w.copy())
        if self.rec:
            self.rec.tick(m, self.x, self.y, self.phi, self.w, self.alive, self.targets)
        self.ticks = k + 1
        for i in sorted(answers):
            b = answers[i].beacon
            if b is not None and self.alive[i] and not self.failed[i]:
                routed = self.radio.send(k, i, b, beacon_size(b), self.x, self.y, self.alive & ~self.failed)
                if self.on_route is not None:
                    for j, delay in routed:
                        self.on_route(j, b, delay)
        reason = None
        if spec.stop_coverage is not None and m.coverage >= spec.stop_coverage:
            reason = "coverage_target"
        elif k >= spec.max_ticks:
            reason = "duration"
        elif not self.alive.any():
            reason = "no_uav_left"
        if reason is None:
            self.x, self.y, self.phi = step_unicycle(self.x, self.y, self.phi, self.w, p.v, p.T, p.w_max, self.alive)
            if self.rec and k % self.rec.summary_every == 0:
                self.rec.summary(self.summary(False))
        return m, reason

    def summary(self, complete: bool, reason: str | None = None) -> dict[str, Any]:
        from .engine import build_summary

        sim = max(self.ticks - 1, 1) * self.spec.params.T
        s = build_summary(self.spec, self.truth, engine=self.engine, ticks=self.ticks,
                          wall_s=time.perf_counter() - self.start, complete=complete,
                          **self.radio.stats(self.spec.uavs, sim), **self.extra)
        s["uavs_failed"] = int(self.failed.sum())
        if reason is not None:
            s["end_reason"] = reason
        return s

    def finish(self, reason: str, agent_maps: dict[int, np.ndarray] | None = None) -> dict[str, Any]:
        self.finished = True
        s = self.summary(True, reason)
        if self.rec:
            last = max(self.ticks - 1, 0)
            self.rec.event(last, last * self.spec.params.T, "run_ended", reason=reason)
            self.rec.summary(s)
            (self.rec.out / "links.json").write_text(json.dumps(self.radio.link_table(), indent=1))
            self.rec.maps(self.truth, agent_maps or {})
            self.rec.close()
        return s
