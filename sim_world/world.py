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
from antiflock_agents.mission import Event, MissionSpec

from .initial import initial_poses, world_rng
from .kinematics import step_unicycle
from .metrics import GroundTruth, TickMetrics
from .radio import RadioMedium
from .recording import RunRecorder

__all__ = ["BEACON_OVERHEAD_BYTES", "Answer", "WorldSim", "beacon_size", "build_summary"]

# sender, tick, pose, seq, flags on the wire (msgpack), beside the delta bytes
BEACON_OVERHEAD_BYTES = 48


def beacon_size(b: Beacon) -> int:
    return len(b.delta) + len(b.payload) + BEACON_OVERHEAD_BYTES + 2 * len(b.resync)


@dataclass(frozen=True, slots=True)
class Answer:
    w: float
    target_x: float
    target_y: float
    beacon: Beacon | None
    known: int = -1  # cells the agent's map knows; -1: not reported


#: how a run may end by its own end condition; anything else (``interrupted``, a lost
#: router, a failed injection, an error) leaves it incomplete
OWN_END_REASONS = ("coverage_target", "duration", "no_uav_left")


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
        "t95_free_s": truth.reached_free[0.95],
        "t99_free_s": truth.reached_free[0.99],
        "out_of_area_s": round(sum(oor), 6),
        "out_of_area_per_uav_s": [round(v, 6) for v in oor],
        "min_separation_m": truth.min_separation if truth.min_separation != float("inf") else None,
        "obstacle_intrusions": int(truth.intrusions.sum()),
        "obstacle_intrusions_per_uav": [int(v) for v in truth.intrusions],
        "time_in_obstacles_s": round(float(truth.obstacle_ticks.sum()) * spec.params.T, 6),
        "separation_violations": truth.separation_violations,
        "separation_m": spec.params.separation,
        **truth.run_metrics(),
    }
    summary.update(extra)
    return summary


class WorldSim:
    def __init__(self, spec: MissionSpec, out: Path | None, engine: str, *, keep_history: bool = True) -> None:
        """``keep_history``: keep every tick's poses and commands in memory (the single-process
        engine returns them); otherwise only the last tick's (a world process of a long run
        has them on disk, in the recording, and its memory stays flat)."""
        self.spec = spec
        self.engine = engine
        self.keep_history = keep_history
        p = spec.params
        self.grid = Grid.from_params(p)
        init = (np.array(spec.initial, dtype=float) if spec.initial
                else initial_poses(p, spec.uavs, spec.seed, spec.obstacles))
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
        self.frozen: set[int] = set()
        self._held: dict[int, list[Beacon]] = {}
        self._next_event = 0
        self.known = np.zeros(spec.uavs, dtype=np.int64)  # cells each agent's map knows (from answers)
        self._recovering: dict[int, int] = {}  # restarted UAV → tick of restart
        self.recoveries: list[int] = []
        self._rejoining: dict[int, int] = {}  # rejoined UAV → tick it flew again
        self.reconvergences: list[int] = []
        self._measured: tuple[int, TickMetrics] | None = None
        # kept back by end_tick(write_later=True) until write_tick: tick rows, a summary
        self._unwritten_row: tuple[Any, ...] | None = None
        self._unwritten_summary: dict[str, Any] | None = None
        self.restarts = 0
        self.unscripted_losses: list[dict[str, Any]] = []  # UAVs lost to something the scenario did not do
        self.incidents: dict[str, int] = {}  # other reasons the run is not what its scenario and seed say
        self.event_counts: dict[str, int] = {}
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        # realtime worlds deliver radio themselves: (receiver, beacon, delay s, tick heard at,
        # arriving as that tick starts) per reception
        self.on_route: Callable[[int, Beacon, float, int, bool], None] | None = None
        self.event(0, "run_started", uavs=spec.uavs, seed=spec.seed, engine=engine)

    def pose(self, i: int) -> Pose:
        return Pose(float(self.x[i]), float(self.y[i]), float(self.phi[i]))

    def sent_pose(self, i: int) -> tuple[float, float, float]:
        """UAV i's pose as the tick being answered carried it (poses move only in end_tick)."""
        return float(self.x[i]), float(self.y[i]), float(self.phi[i])

    def live(self) -> list[int]:
        return np.flatnonzero(self.alive).tolist()

    def due_events(self, k: int) -> list[Event]:
        """The timeline's events for tick k, in order. Medium changes (radio, partition,
        heal) are applied here; process events are returned for the engine to carry out."""
        return [ev for _, ev in self.due_events_indexed(k)]

    def due_events_indexed(self, k: int) -> list[tuple[int, Event]]:
        """As :meth:`due_events`, with each process event's index in the timeline (a
        supervisor checks that what it is asked to do is that event of the scenario)."""
        T = self.spec.params.T
        out = []
        while self._next_event < len(self.spec.events) and self.spec.events[self._next_event].tick(T) <= k:
            index, ev = self._next_event, self.spec.events[self._next_event]
            self._next_event += 1
            if ev.kind == "radio":
                self.radio.config = replace(self.radio.config, **ev.radio)
                self.event(k, "radio_changed", **ev.radio)
            elif ev.kind == "partition":
                self.radio.partition = {u: g for g, members in enumerate(ev.groups, start=1) for u in members}
                self.event(k, "partitioned", groups=[list(g) for g in ev.groups])
            elif ev.kind == "heal":
                self.radio.partition = {}
                # every UAV flying is back in touch with the others: measure how long maps take
                self._rejoining.update({int(i): k for i in np.flatnonzero(self.alive & ~self.failed)})
                self.event(k, "healed")
            else:
                self.event(k, f"inject_{ev.kind}", uav=ev.uav)
                out.append((index, ev))
        return out

    def deliver(self, k: int) -> dict[int, list[Beacon]]:
        """Beacons arriving at tick k. A frozen UAV's are held and handed over on thaw."""
        got = self.radio.deliver(k)
        for i in list(got):
            if i in self.frozen:
                self._held.setdefault(i, []).extend(got.pop(i))
        for i in [i for i in self._held if i not in self.frozen]:
            got[i] = self._held.pop(i) + got.get(i, [])
        return got

    def freeze(self, k: int, i: int) -> None:
        self.frozen.add(i)
        self.event(k, "uav_frozen", uav=i)

    def thaw(self, k: int, i: int) -> None:
        self.frozen.discard(i)
        self.event(k, "uav_thawed", uav=i)

    def restarted(self, k: int, i: int) -> None:
        """A fresh agent with an empty map now flies UAV i (back in the air if it had failed)."""
        self.frozen.discard(i)
        self._held.pop(i, None)
        if self.failed[i]:
            self.failed[i] = False
            self.alive[i] = True
        self._recovering[i] = k
        self.restarts += 1
        self.event(k, "uav_restarted", uav=i)

    def add_uav(self, k: int, ev: Event) -> int:
        """Spawn: a new UAV with the next id, at ``ev.pose`` or a seeded random pose."""
        i = self.x.size
        if ev.pose is not None:
            x, y, phi = ev.pose
        else:
            rng = world_rng(self.spec.seed, 100 + i)
            p = self.spec.params
            x, y, phi = rng.uniform(0, p.area_w), rng.uniform(0, p.area_h), rng.uniform(-np.pi, np.pi)
        self.x = np.append(self.x, x)
        self.y = np.append(self.y, y)
        self.phi = np.append(self.phi, phi)
        self.alive = np.append(self.alive, True)
        self.failed = np.append(self.failed, False)
        self.w = np.append(self.w, 0.0)
        self.targets = np.vstack([self.targets, [np.nan, np.nan]])
        self.known = np.append(self.known, 0)
        self.truth.resize(i + 1)
        self.event(k, "uav_spawned", uav=i, x=float(x), y=float(y), phi=float(phi))
        return i

    def _disk(self) -> int:
        """Cells of one sensor disk: what a UAV in flight may know more than another."""
        p = self.spec.params
        return int(np.pi * (p.Rs / p.cell) ** 2) + 1

    def _near(self, i: int, among: np.ndarray) -> np.ndarray:
        """The UAVs of ``among`` (a mask) within radio range of UAV ``i``, ``i`` left out."""
        d = np.hypot(self.x - self.x[i], self.y - self.y[i])
        near = np.flatnonzero(among & (d < self.spec.params.Rc))
        return near[near != i]

    def _check_recovery(self, k: int) -> None:
        """A restarted UAV has recovered its map when it knows at least as many cells as
        every live UAV within radio range, less one sensor disk (still in flight)."""
        disk = self._disk()
        for i, k0 in list(self._recovering.items()):
            if not self.alive[i]:
                continue
            near = self._near(i, self.alive)
            if near.size and self.known[i] >= self.known[near].max() - disk:
                del self._recovering[i]
                self.recoveries.append(k - k0)
                self.event(k, "map_recovered", uav=i, ticks=k - k0, known=int(self.known[i]))

    def _check_reconvergence(self, k: int) -> None:
        """A UAV back from a partition (its process was unreachable, not restarted: it kept its
        map) and its neighbours have reconverged when each of them knows as many cells as the
        rejoined one and it as many as each of them, within one sensor disk (still in flight).
        Equal counts are what converged maps must show; they do not prove the same cells."""
        disk = self._disk()
        for i, k0 in list(self._rejoining.items()):
            if not self.alive[i]:
                continue
            near = self._near(i, self.alive & ~self.failed)  # flying and reachable
            if near.size and bool(np.all(np.abs(self.known[near] - self.known[i]) <= disk)):
                del self._rejoining[i]
                self.reconvergences.append(k - k0)
                self.event(k, "map_reconverged", uav=i, ticks=k - k0, known=int(self.known[i]))

    def event(self, k: int, kind: str, **fields: Any) -> None:
        t = k * self.spec.params.T
        self.event_counts[kind] = self.event_counts.get(kind, 0) + 1
        if self.rec:
            self.rec.event(k, t, kind, **fields)
        if self.on_event:
            self.on_event({"tick": k, "t": round(t, 6), "event": kind, **fields})

    def fail(self, k: int, i: int, reason: str, *, scripted: bool = True, **fields: Any) -> None:
        """A UAV is lost (its agent died). ``remove``: it stops; ``fly_on``: it keeps its last
        command. ``scripted``: the scenario caused it (a kill); an unscripted loss leaves the
        run incomplete."""
        if self.failed[i]:
            return
        if not scripted:
            self.unscripted_losses.append({"tick": k, "uav": i, "reason": reason})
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
        self._rejoining[i] = k
        self.event(k, "uav_rejoined", uav=i)

    def measure(self, k: int) -> TickMetrics:
        """Ground truth of tick ``k`` from the poses of tick ``k``; the distributed world calls
        it while the agents think, ``end_tick`` otherwise (same numbers: answers do not enter)."""
        m = self.truth.update(k, self.x, self.y, self.alive)
        self._measured = (k, m)
        return m

    def end_tick(self, k: int, answers: dict[int, Answer], *,
                 write_later: bool = False) -> tuple[TickMetrics, str | None]:
        """Integrate tick ``k``. ``write_later``: keep tick ``k``'s recording (its rows and,
        every ``summary_every`` ticks, the summary, both taken now) until :meth:`write_tick`,
        so that a distributed world can send tick ``k + 1`` first and write while the agents
        think. What is on disk is still every tick up to a complete one."""
        spec, p = self.spec, self.spec.params
        for i, a in answers.items():
            self.w[i] = a.w
            self.targets[i] = (a.target_x, a.target_y)
            if a.known >= 0:
                self.known[i] = a.known
        if self._recovering:
            self._check_recovery(k)
        if self._rejoining:
            self._check_reconvergence(k)
        measured, self._measured = self._measured, None
        m = measured[1] if measured is not None and measured[0] == k else self.truth.update(k, self.x, self.y,
                                                                                             self.alive)
        self.truth.map_staleness([a.known for a in answers.values() if a.known >= 0])
        for i in m.entered_obstacle:
            self.event(k, "obstacle_entry", uav=i, x=float(self.x[i]), y=float(self.y[i]))
        for i in m.left_area:
            self.event(k, "boundary_exit", uav=i, x=float(self.x[i]), y=float(self.y[i]))
        for u, v, dist in m.too_close:
            self.event(k, "separation_violation", uavs=[u, v], distance=round(dist, 3))
        for th in m.reached:
            self.event(k, "coverage_reached", threshold=th, coverage=m.coverage)
        if not self.keep_history:
            self.trajectory.clear()
            self.commands.clear()
        self.trajectory.append(np.stack([self.x, self.y, self.phi], axis=1))
        self.commands.append(self.w.copy())
        self.write_tick()  # the previous tick's, if it was kept back
        if self.rec:
            if write_later:  # copies: the world may change these before it writes
                self._unwritten_row = (m, self.x.copy(), self.y.copy(), self.phi.copy(), self.w.copy(),
                                       self.alive.copy(), self.targets.copy())
            else:
                self.rec.tick(m, self.x, self.y, self.phi, self.w, self.alive, self.targets)
        self.ticks = k + 1
        for i in sorted(answers):
            b = answers[i].beacon
            if b is not None and self.alive[i] and not self.failed[i]:
                routed = self.radio.send(k, i, b, beacon_size(b), self.x, self.y, self.alive & ~self.failed)
                if self.on_route is not None:
                    for j, delay, at, exact in routed:
                        self.on_route(j, b, delay, at, exact)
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
                self._unwritten_summary = self.summary(False)
        if not write_later or reason is not None:
            self.write_tick()
        return m, reason

    def write_tick(self) -> None:
        """Write the recording :meth:`end_tick` kept back, if any: the rows, then the summary."""
        row, summary = self._unwritten_row, self._unwritten_summary
        self._unwritten_row = self._unwritten_summary = None
        if self.rec:
            if row is not None:
                self.rec.tick(*row)
            if summary is not None:
                self.rec.summary(summary)

    def incident(self, what: str, n: int = 1) -> None:
        """Something happened that makes this run not the pure outcome of its scenario and
        seed (a lockstep deadline missed, two answers for one tick, a failed injection):
        counted by ``what``; any incident leaves the run incomplete."""
        if len(self.incidents) < 32 or what in self.incidents:
            self.incidents[what] = self.incidents.get(what, 0) + n

    def shortfalls(self, reason: str) -> list[str]:
        """Why a run that ended for ``reason`` is not complete (empty: it is)."""
        out = [] if reason in OWN_END_REASONS else [f"ended by {reason}, not by its own end condition"]
        if self.unscripted_losses:
            lost = sorted({e["uav"] for e in self.unscripted_losses})
            out.append(f"{len(lost)} UAV(s) lost to something the scenario did not do: {lost[:20]}")
        out += [f"{what} ({n}×)" for what, n in self.incidents.items()]
        return out

    def summary(self, final: bool, reason: str | None = None) -> dict[str, Any]:
        sim = max(self.ticks - 1, 1) * self.spec.params.T
        short = self.shortfalls(reason or "unknown") if final else []
        s = build_summary(self.spec, self.truth, engine=self.engine, ticks=self.ticks,
                          wall_s=time.perf_counter() - self.start, complete=final and not short,
                          **self.radio.stats(self.spec.uavs, sim), **self.extra)
        s["finished"] = final
        s["incomplete_because"] = short if final else []
        s["unscripted_losses"] = self.unscripted_losses[:100]
        s["incidents"] = dict(self.incidents)
        s["uavs_failed"] = int(self.failed.sum())
        s["uavs_total"] = int(self.x.size)
        s["restarts"] = self.restarts
        s["map_recovery_ticks"] = list(self.recoveries)
        s["rejoin_convergence_ticks"] = list(self.reconvergences)
        s["event_counts"] = dict(self.event_counts)
        if reason is not None:
            s["end_reason"] = reason
        return s

    def finish(self, reason: str, agent_maps: dict[int, np.ndarray] | None = None) -> dict[str, Any]:
        self.write_tick()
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
