"""Scheduled events of a mission: failures to inject and changes of the radio medium.

Events fire at a simulated time, i.e. at tick ``round(at / T)``; ties keep the file's
order (the timeline is totally ordered by (tick, position)). In lockstep every event
fires at its exact tick, so a scenario with a seed replays identically.

Kinds: ``kill`` (SIGKILL the agent's process: its UAV fails), ``freeze`` / ``thaw``
(SIGSTOP / SIGCONT: the UAV keeps flying on its last command, receives nothing, then
catches up), ``restart`` (a fresh process, same id, empty map), ``spawn`` (a new UAV with
the next id), ``radio`` (change the medium from then on), ``partition`` (groups that
cannot hear each other) and ``heal``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["EVENT_KINDS", "PROCESS_KINDS", "Event"]

EVENT_KINDS = ("kill", "freeze", "thaw", "restart", "spawn", "radio", "partition", "heal")
PROCESS_KINDS = ("kill", "freeze", "thaw", "restart", "spawn")  # act on agent processes


@dataclass(frozen=True, slots=True)
class Event:
    at: float
    kind: str
    uav: int | None = None  # kill, freeze, thaw, restart; spawn: the id it gets
    pose: tuple[float, float, float] | None = None  # spawn: (x, y, heading rad); None: seeded random
    policy: str | None = None  # spawn
    radio: dict[str, Any] = field(default_factory=dict)  # radio: RadioConfig fields
    groups: tuple[tuple[int, ...], ...] = ()  # partition

    def tick(self, T: float) -> int:
        return round(self.at / T)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"at": self.at, "kind": self.kind}
        if self.uav is not None:
            d["uav"] = self.uav
        if self.pose is not None:
            d["pose"] = list(self.pose)
        if self.policy is not None:
            d["policy"] = self.policy
        if self.radio:
            d["radio"] = dict(self.radio)
        if self.groups:
            d["groups"] = [list(g) for g in self.groups]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Event:
        return cls(float(d["at"]), str(d["kind"]), d.get("uav"),
                   tuple(d["pose"]) if d.get("pose") is not None else None,
                   d.get("policy"), dict(d.get("radio", {})), tuple(tuple(g) for g in d.get("groups", [])))
