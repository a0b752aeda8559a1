"""The single-process engine: N agent cores, the true world and an ideal radio.

It steps exactly the functions the agent processes run (:class:`AgentCore`), with the
radio semantics of the distributed lockstep runtime: a beacon sent at tick k reaches
every live UAV within Rc of the sender *at tick k* and is merged at tick k + 1.
Deterministic for a given :class:`MissionSpec` (seeded; no clocks in the loop).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.beacon import Beacon
from antiflock_agents.core import AgentCore, Pose
from antiflock_agents.geometry import Grid

from .initial import initial_poses
from .kinematics import step_unicycle
from .metrics import GroundTruth, TickMetrics
from .mission import MissionSpec
from .recording import RunRecorder

__all__ = ["BEACON_OVERHEAD_BYTES", "InprocEngine", "RunResult", "build_summary"]

# sender, tick, pose, seq, flags on the wire (msgpack), beside the delta bytes
BEACON_OVERHEAD_BYTES = 48


@dataclass(slots=True)
class RunResult:
    summary: dict[str, Any]
    trajectory: np.ndarray  # (ticks, N, 3) x, y, φ
    commands: np.ndarray  # (ticks, N)
    agents: dict[int, AgentCore] = field(default_factory=dict)
    truth: GroundTruth | None = None
    out: Path | None = None


def build_summary(spec: MissionSpec, truth: GroundTruth, *, engine: str, ticks: int, wall_s: float,
                  complete: bool, **extra: Any) -> dict[str, Any]:
    oor = truth.out_of_area_s()
    sim_time = max(0, ticks - 1) * spec.params.T
    summary: dict[str, Any] = {
        "uavs": spec.uavs,
        "seed": spec.seed,
        "engine": engine,
        "scenario": spec.name,
        "complete": complete,
        "ticks": ticks,
        "sim_time_s": round(sim_time, 6),
        "wall_s": round(wall_s, 3),
        "coverage_final": truth.coverage,
        "coverage_max_possible": truth.max_coverage,
        "t90_s": truth.reached[0.90],
        "t95_s": truth.reached[0.95],
        "t99_s": truth.reached[0.99],
        "out_of_area_s": round(sum(oor), 6),
        "out_of_area_per_uav_s": [round(v, 6) for v in oor],
        "min_separation_m": truth.min_separation if truth.min_separation != float("inf") else None,
        "obstacle_intrusions": int(truth.intrusions.sum()),
        "obstacle_intrusions_per_uav": [int(v) for v in truth.intrusions],
        "time_in_obstacles_s": round(float(truth.obstacle_ticks.sum()) * spec.params.T, 6),
    }
    summary.update(extra)
    return summary


class InprocEngine:
    """Run a mission in this process. ``progress(metrics)`` is called every tick."""

    def __init__(self, spec: MissionSpec, out: Path | None = None,
                 progress: Callable[[TickMetrics], None] | None = None) -> None:
        self.spec = spec
        self.out = out
        self.progress = progress
        p = spec.params
        self.grid = Grid.from_params(p)
        init = np.array(spec.initial, dtype=float) if spec.initial else initial_poses(p, spec.uavs, spec.seed)
        self.x, self.y, self.phi = init[:, 0].copy(), init[:, 1].copy(), init[:, 2].copy()
        self.alive = np.ones(spec.uavs, dtype=bool)
        self.agents = {i: AgentCore(i, p, self.grid, spec.obstacles, spec.policy_of(i), spec.seed)
                       for i in range(spec.uavs)}
        self.truth = GroundTruth(p, self.grid, spec.obstacles, spec.uavs)

    def run(self) -> RunResult:
        spec, p = self.spec, self.spec.params
        n = spec.uavs
        rec = RunRecorder(self.out, spec.to_dict() | {"engine": "inproc"}) if self.out else None
        inbox: list[list[Beacon]] = [[] for _ in range(n)]
        traj, cmds = [], []
        w = np.zeros(n)
        targets = np.full((n, 2), np.nan)
        sent = delivered = bytes_sent = 0
        start = time.perf_counter()
        ticks = 0
        rc2 = p.Rc * p.Rc
        reason = "interrupted"
        if rec:
            rec.event(0, 0.0, "run_started", uavs=n, seed=spec.seed, engine="inproc")
        try:
            for k in range(spec.max_ticks + 1):
                beacons: list[Beacon] = []
                for i in range(n):
                    if not self.alive[i]:
                        continue
                    cmd, b = self.agents[i].step(k, Pose(float(self.x[i]), float(self.y[i]), float(self.phi[i])),
                                                 inbox[i])
                    w[i] = cmd.w
                    targets[i] = (cmd.target_x, cmd.target_y)
                    beacons.append(b)
                m = self.truth.update(k, self.x, self.y, self.alive)
                traj.append(np.stack([self.x, self.y, self.phi], axis=1))
                cmds.append(w.copy())
                if rec:
                    rec.tick(m, self.x, self.y, self.phi, w, self.alive, targets)
                ticks = k + 1
                # ideal radio: receivers within Rc of the sender at send time, merged at k+1
                inbox = [[] for _ in range(n)]
                for b in beacons:
                    sent += 1
                    bytes_sent += len(b.delta) + BEACON_OVERHEAD_BYTES
                    dx = self.x - self.x[b.sender]
                    dy = self.y - self.y[b.sender]
                    for j in np.flatnonzero(self.alive & (dx * dx + dy * dy < rc2)):
                        if j != b.sender:
                            inbox[j].append(b)
                            delivered += 1
                if self.progress:
                    self.progress(m)
                if spec.stop_coverage is not None and m.coverage >= spec.stop_coverage:
                    reason = "coverage_target"
                    break
                if k == spec.max_ticks:
                    reason = "duration"
                    break
                self.x, self.y, self.phi = step_unicycle(self.x, self.y, self.phi, w, p.v, p.T, p.w_max, self.alive)
                if rec and k % rec.summary_every == 0:
                    rec.summary(self._summary(ticks, time.perf_counter() - start, False, sent, delivered, bytes_sent))
        finally:
            wall = time.perf_counter() - start
            summary = self._summary(ticks, wall, True, sent, delivered, bytes_sent)
            summary["end_reason"] = reason
            if rec:
                rec.event(max(ticks - 1, 0), max(ticks - 1, 0) * p.T, "run_ended", reason=reason)
                rec.summary(summary)
                rec.maps(self.truth, {i: a.map.stamps for i, a in self.agents.items()})
                rec.close()
        return RunResult(summary, np.array(traj), np.array(cmds), self.agents, self.truth, self.out)

    def _summary(self, ticks: int, wall: float, complete: bool, sent: int, delivered: int,
                 nbytes: int) -> dict[str, Any]:
        sim = max(ticks - 1, 1) * self.spec.params.T
        return build_summary(
            self.spec, self.truth, engine="inproc", ticks=ticks, wall_s=wall, complete=complete,
            messages_sent=sent, messages_delivered=delivered, messages_dropped=0,
            bytes_per_uav_s=round(nbytes / self.spec.uavs / sim, 3),
            keyframes_sent=sum(a.stats.keyframes_sent for a in self.agents.values()),
            delta_bytes_mean=round(sum(a.stats.bytes_sent for a in self.agents.values()) / max(sent, 1), 3),
        )
