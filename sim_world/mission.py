"""What a run is asked to do: parameters, swarm, obstacles, seed and stop condition."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from antiflock_agents.errors import ConfigError
from antiflock_agents.geometry import Circle, Obstacle, Rect
from antiflock_agents.params import Params
from antiflock_agents.policy import POLICIES

from .events import EVENT_KINDS, PROCESS_KINDS, Event
from .radio import RadioConfig

__all__ = ["PAPER_OBSTACLES", "MissionSpec"]

# §4.3: circles r = 90 m at (590, 790) and r = 110 m at (1410, 610); a 200 m square
# "located at (1600, 1300)", read as its centre.
PAPER_OBSTACLES: tuple[Obstacle, ...] = (
    Circle(590.0, 790.0, 90.0),
    Circle(1410.0, 610.0, 110.0),
    Rect.centred(1600.0, 1300.0, 200.0, 200.0),
)


@dataclass(frozen=True, slots=True)
class MissionSpec:
    params: Params = field(default_factory=Params)
    uavs: int = 5
    seed: int = 1
    duration_s: float = 1200.0
    stop_coverage: float | None = 0.99  # None: run for the whole duration
    obstacles: tuple[Obstacle, ...] = ()
    policies: tuple[str, ...] = ("antiflock",)  # one for all, or one per UAV
    initial: tuple[tuple[float, float, float], ...] | None = None  # explicit (x, y, φ) per UAV
    name: str = "paper"
    radio: RadioConfig = field(default_factory=RadioConfig)
    on_failure: str = "remove"  # a killed agent's UAV: "remove" (stops) or "fly_on" (last command)
    deadline_s: float = 5.0  # lockstep: how long the world waits for an agent's answer (wall s)
    events: tuple[Event, ...] = ()  # the timeline (see sim_world/events.py), ordered by time

    def __post_init__(self) -> None:
        if not isinstance(self.uavs, int) or self.uavs < 1:
            raise ConfigError("uavs", f"must be an integer >= 1, got {self.uavs!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", f"must be an integer >= 0, got {self.seed!r}")
        if not self.duration_s > 0:
            raise ConfigError("duration", f"must be > 0 s, got {self.duration_s!r}")
        if self.stop_coverage is not None and not 0 < self.stop_coverage <= 1:
            raise ConfigError("stop_coverage", f"must be in (0, 1], got {self.stop_coverage!r}")
        if len(self.policies) not in (1, self.uavs):
            raise ConfigError("policies", f"give one policy or one per UAV ({self.uavs}), got {len(self.policies)}")
        for p in self.policies:
            if p not in POLICIES:
                raise ConfigError("policy", f"unknown policy {p!r} (known: {', '.join(POLICIES)})")
        if self.on_failure not in ("remove", "fly_on"):
            raise ConfigError("on_failure", f"must be remove or fly_on, got {self.on_failure!r}")
        if not self.deadline_s > 0:
            raise ConfigError("deadline", f"must be > 0 s, got {self.deadline_s!r}")
        last, n = -1.0, self.uavs
        for idx, ev in enumerate(self.events):
            where = f"events[{idx}]"
            if ev.kind not in EVENT_KINDS:
                raise ConfigError(f"{where}.kind", f"unknown event {ev.kind!r} (known: {', '.join(EVENT_KINDS)})")
            if ev.at < last:
                raise ConfigError(f"{where}.at", f"events out of order: {ev.at:g} s after {last:g} s")
            last = ev.at
            if ev.kind == "spawn":
                if ev.uav != n:
                    raise ConfigError(f"{where}.uav", f"a spawned UAV gets the next id, {n}, not {ev.uav}")
                n += 1
            elif ev.kind in PROCESS_KINDS and (ev.uav is None or not 0 <= ev.uav < n):
                raise ConfigError(f"{where}.uav", f"UAV {ev.uav} does not exist (ids 0…{n - 1} at {ev.at:g} s)")
            if ev.kind == "radio":
                replace(self.radio, **ev.radio)  # validates the fields and values
        if self.initial is not None and len(self.initial) != self.uavs:
            raise ConfigError("initial", f"needs one pose per UAV ({self.uavs}), got {len(self.initial)}")

    def policy_of(self, uav: int) -> str:
        for ev in self.events:
            if ev.kind == "spawn" and ev.uav == uav and ev.policy:
                return ev.policy
        if uav >= self.uavs:
            return self.policies[0]
        return self.policies[0] if len(self.policies) == 1 else self.policies[uav]

    @property
    def max_uavs(self) -> int:
        return self.uavs + sum(1 for ev in self.events if ev.kind == "spawn")

    @property
    def max_ticks(self) -> int:
        return round(self.duration_s / self.params.T)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "uavs": self.uavs,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "stop_coverage": self.stop_coverage,
            "policies": list(self.policies),
            "initial": [list(p) for p in self.initial] if self.initial else None,
            "obstacles": [ob.to_dict() for ob in self.obstacles],
            "params": self.params.to_dict(),
            "radio": self.radio.to_dict(),
            "on_failure": self.on_failure,
            "deadline_s": self.deadline_s,
            "events": [ev.to_dict() for ev in self.events],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MissionSpec:
        """Inverse of ``to_dict`` (the resolved scenario agents and the world read)."""
        from antiflock_agents.geometry import obstacle_from_dict

        return cls(
            params=Params(**d["params"]), uavs=int(d["uavs"]), seed=int(d["seed"]),
            duration_s=float(d["duration_s"]), stop_coverage=d["stop_coverage"],
            obstacles=tuple(obstacle_from_dict(o) for o in d["obstacles"]),
            policies=tuple(d["policies"]),
            initial=tuple(tuple(p) for p in d["initial"]) if d.get("initial") else None,
            name=d.get("name", "paper"), radio=RadioConfig(**d.get("radio", {})),
            on_failure=d.get("on_failure", "remove"), deadline_s=float(d.get("deadline_s", 5.0)),
            events=tuple(Event.from_dict(e) for e in d.get("events", [])))

