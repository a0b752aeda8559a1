"""The single-process engine: N agent cores, the true world and its radio medium.

It steps exactly the functions the agent processes run (:class:`AgentCore`), with the
radio semantics of the distributed lockstep runtime (:class:`WorldSim`): with the ideal
radio a beacon sent at tick k reaches every live UAV within Rc of the sender *at tick k*
and is merged at tick k + 1.
Deterministic for a given :class:`MissionSpec` (seeded; no clocks in the loop).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.core import AgentCore
from antiflock_agents.coverage import DeltaDecoder
from antiflock_agents.errors import ConfigError, Interrupted, PolicyError
from antiflock_agents.mission import Event, MissionSpec
from antiflock_agents.wire import AGE_OVERFLOW

from .metrics import GroundTruth, TickMetrics, neighbour_age_summary
from .world import Answer, WorldSim

__all__ = ["InprocEngine", "RunResult"]

log = logging.getLogger("antiflock.engine")


@dataclass(slots=True)
class RunResult:
    summary: dict[str, Any]
    trajectory: np.ndarray  # (ticks, N, 3) x, y, φ
    commands: np.ndarray  # (ticks, N)
    agents: dict[int, AgentCore] = field(default_factory=dict)
    truth: GroundTruth | None = None
    out: Path | None = None


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """Per-tick arrays as one, padded with NaN before UAVs were spawned."""
    if not rows:
        return np.empty(0)
    n = max(r.shape[0] for r in rows)
    out = np.full((len(rows), n, *rows[0].shape[1:]), np.nan)
    for k, r in enumerate(rows):
        out[k, : r.shape[0]] = r
    return out


class InprocEngine:
    """Run a mission in this process. ``progress(metrics)`` is called every tick."""

    def __init__(self, spec: MissionSpec, out: Path | None = None,
                 progress: Callable[[TickMetrics], None] | None = None) -> None:
        self.spec = spec
        self.out = out
        self.progress = progress
        self.sim = WorldSim(spec, out, "inproc")
        # one decoder for every in-process agent: a beacon heard by many is decoded once
        self.decoder = DeltaDecoder(self.sim.grid.nx, self.sim.grid.ny, capacity=2 * spec.max_uavs + 64)
        self.agents = {i: self._new_agent(i) for i in range(spec.uavs)}
        self.dead_maps: dict[int, np.ndarray] = {}

    @property
    def truth(self) -> GroundTruth:
        return self.sim.truth

    def _new_agent(self, i: int, restarted: bool = False) -> AgentCore:
        return AgentCore.for_mission(self.spec, i, self.sim.grid, restarted=restarted, decoder=self.decoder)

    def _inject(self, k: int, ev: Event) -> None:
        """Process events, carried out on the in-process agents exactly as the launcher's
        supervisor carries them out on real processes."""
        sim = self.sim
        assert ev.uav is not None
        if ev.kind == "kill":
            dead = self.agents.pop(ev.uav, None)
            if dead is not None:  # kept for the record (a killed process could not report it)
                self.dead_maps[ev.uav] = dead.map.stamps.copy()
            sim.fail(k, ev.uav, "killed")
        elif ev.kind == "freeze":
            sim.freeze(k, ev.uav)
        elif ev.kind == "thaw":
            sim.thaw(k, ev.uav)
        elif ev.kind == "restart":
            self.agents[ev.uav] = self._new_agent(ev.uav, restarted=True)
            sim.restarted(k, ev.uav)
        elif ev.kind == "spawn":
            i = sim.add_uav(k, ev)
            self.agents[i] = self._new_agent(i)

    def _tick(self, k: int) -> str | None:
        sim = self.sim
        for ev in sim.due_events(k):
            self._inject(k, ev)
        inbox = sim.deliver(k)
        answers = {}
        for i in sim.live():
            if i in sim.frozen or i not in self.agents:
                continue  # a frozen agent computes nothing; its UAV holds its last command
            a = self.agents[i]
            try:
                cmd, b = a.step(k, sim.pose(i), inbox.get(i, ()))
            except Exception as exc:  # its policy broke the contract or raised: the UAV is lost, as a
                # distributed agent that stops on it (exit 6) loses its UAV; the run is not complete
                why = str(exc) if isinstance(exc, PolicyError) else (
                    f"policy {a.policy_name!r} raised {type(exc).__name__}: {str(exc)[:160]}")
                self.dead_maps[i] = self.agents.pop(i).map.stamps.copy()
                sim.fail(k, i, f"agent stopped: {why}", scripted=False)
                continue
            answers[i] = Answer(cmd.w, cmd.target_x, cmd.target_y, b, a.map.known_cells())
        m, end = sim.end_tick(k, answers)
        if self.progress:
            self.progress(m)
        return end

    def advance(self, through: int, halted: Callable[[], bool] | None = None) -> None:
        """Fly ticks 0 … ``through`` and stop there, the run not ended: the state a resumed
        lockstep run continues from (a lockstep run is a pure function of its scenario and
        seed). ``ConfigError`` if the mission ends before. ``halted`` is asked every tick (a
        computation in a thread cannot be cancelled; a signal sets it): ``Interrupted``."""
        for k in range(through + 1):
            if halted is not None and halted():
                raise Interrupted(f"interrupted while rebuilding the run's state (at tick {k} of {through})")
            if self._tick(k):
                raise ConfigError("tick", f"the mission ends at tick {k}, before tick {through}")

    def run(self) -> RunResult:
        sim = self.sim
        reason = "interrupted"
        summary: dict[str, Any] = {}
        try:
            for k in range(self.spec.max_ticks + 1):
                end = self._tick(k)
                if end:
                    reason = end
                    break
        finally:
            for i, a in self.agents.items():
                failed = a.finish(reason)
                if failed:  # logged, as a distributed agent logs it; the run's record is kept whatever it does
                    log.error("uav %d: %s", i, failed)
            sim.extra = {"keyframes_sent": sum(a.stats.keyframes_sent for a in self.agents.values()),
                         "payloads_refused": sum(a.stats.payloads_refused for a in self.agents.values()),
                         # the agents that could report at the end, as in the distributed run: not
                         # a killed, failed or frozen one (docs/outputs.md)
                         **neighbour_age_summary(((a.stats.neighbour_ages, a.stats.neighbour_age_sum)
                                                  for i, a in sorted(self.agents.items()) if i not in sim.frozen),
                                                 self.spec.params.T, AGE_OVERFLOW)}
            maps = self.dead_maps | {i: a.map.stamps for i, a in self.agents.items()}
            summary = sim.finish(reason, dict(sorted(maps.items())))
        return RunResult(summary, _stack(sim.trajectory), _stack(sim.commands), self.agents, sim.truth, self.out)
