"""What a run is asked to do — the mission's types both sides share: :class:`MissionSpec`
(parameters, swarm, obstacles, seed, stop condition, radio and timeline), :class:`Event`
and :class:`RadioConfig`.

They live on the agent side so that an agent may read a resolved scenario without
importing the simulator. :meth:`MissionSpec.from_dict` is the one strict reader of a
resolved scenario, whether it comes from a file or from the world over Zenoh: every field
is checked, and the size of what a scenario may ask for is bounded (:data:`LIMITS`), so a
forged or careless scenario is a clear ``ConfigError`` naming the field, never a
``MemoryError`` in every agent.

Events
------
Scheduled events of a mission: failures to inject and changes of the radio medium.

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

import math
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError
from .geometry import COORD_MAX, Circle, Obstacle, Rect, obstacle_from_dict
from .params import Params
from .policy import policy_name_problem

__all__ = ["EVENT_KINDS", "LATENCY_KINDS", "LIMITS", "PAPER_OBSTACLES", "PROCESS_KINDS", "Event", "MissionSpec",
           "RadioConfig", "timeline_problems"]

LATENCY_KINDS = ("ticks", "constant", "uniform", "exponential")

#: the most a scenario may ask for (each limit is named in the error that enforces it)
LIMITS: dict[str, int] = {
    "uavs": 10_000,  # UAVs of one mission (the zenoh engine starts at most MAX_PROCESSES of them)
    "cells": 1_000_000,  # grid cells: every agent holds a map and policy arrays of this size
    "obstacles": 1_000,
    "events": 10_000,
    "duration_s": 10 * 24 * 3600,
    "ticks": 100_000_000,  # a mission's ticks (duration / T): a tiny T must not make a run that never ends
    "seed": 2**63,  # the largest seed (NumPy takes any; every reader and the command line hold to this)
    "seeds": 10_000,  # seeds of one experiment (a file's ``seeds``, ``experiment --seeds``)
}


#: the radio's settings at most: far beyond any use, small enough that no conversion or
#: tick count overflows (a latency of 10⁹ ticks, 10⁹ ms: longer than any mission)
RADIO_LIMITS: dict[str, float] = {"latency_ticks": 10**9, "latency_ms": 1e9, "bandwidth_bps": 1e12, "queue_s": 1e6,
                                  "range_m": 1e9}
#: the least bandwidth a radio may have, bits per second (less made a beacon's queueing time infinite)
MIN_BANDWIDTH_BPS = 1.0


NAME_MAX = 200  # characters of a scenario's name


def finite_number(v: Any) -> bool:
    """A real number: an int or a float (not a bool), finite — what a decoded JSON or TOML
    value must be wherever a number is read back."""
    return type(v) in (int, float) and math.isfinite(v)


def name_problem(name: Any) -> str | None:
    """Why ``name`` cannot name a scenario (None if it can): it is also the default run
    directory's name, so it must be a directory name — no '/', no NUL, not '.' or '..'."""
    if not isinstance(name, str) or not 0 < len(name) <= NAME_MAX or len(name.encode(errors="replace")) > NAME_MAX:
        return f"must be a string of 1 to {NAME_MAX} characters (and at most {NAME_MAX} bytes in UTF-8)"
    if set(name) & {"/", "\\"} or name in (".", "..") or not name.isprintable():
        return f"must be a directory name (no '/', no control characters, not '.' or '..'), got {name!r:.40}"
    return None


@dataclass(frozen=True, slots=True)
class RadioConfig:
    latency: str = "ticks"
    latency_ticks: int = 1
    latency_ms: float = 0.0
    latency_ms_max: float = 0.0
    loss: float = 0.0
    loss_edge: float = 0.0
    bandwidth_bps: float | None = None
    queue_s: float = 1.0
    range_m: float | None = None  # None: the mission's Rc

    def __post_init__(self) -> None:
        if self.latency not in LATENCY_KINDS:
            raise ConfigError("radio.latency", f"must be one of {', '.join(LATENCY_KINDS)}, got {self.latency!r:.40}")
        top = RADIO_LIMITS
        if type(self.latency_ticks) is not int or not 1 <= self.latency_ticks <= top["latency_ticks"]:
            raise ConfigError("radio.latency_ticks", f"must be an integer in [1, {top['latency_ticks']:g}], "
                                                     f"got {self.latency_ticks!r:.40}")
        for name in ("latency_ms", "latency_ms_max", "queue_s"):
            v = getattr(self, name)
            hi = top["queue_s" if name == "queue_s" else "latency_ms"]
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 <= v <= hi):
                raise ConfigError(f"radio.{name}", f"must be a number in [0, {hi:g}], got {v!r:.40}")
        if self.latency == "uniform" and self.latency_ms_max < self.latency_ms:
            raise ConfigError("radio.latency_ms_max", "must be >= radio.latency_ms for a uniform latency")
        for name in ("loss", "loss_edge"):
            v = getattr(self, name)
            if not (finite_number(v) and 0 <= v <= 1):
                raise ConfigError(f"radio.{name}", f"must be in [0, 1], got {v!r:.40}")
        if self.bandwidth_bps is not None and not (finite_number(self.bandwidth_bps)
                                                   and MIN_BANDWIDTH_BPS <= self.bandwidth_bps <= top["bandwidth_bps"]):
            raise ConfigError("radio.bandwidth_bps", f"must be in [{MIN_BANDWIDTH_BPS:g}, {top['bandwidth_bps']:g}] "
                                                     f"bits/s, got {self.bandwidth_bps!r:.40}")
        if self.range_m is not None and not (finite_number(self.range_m) and 0 < self.range_m <= top["range_m"]):
            raise ConfigError("radio.range_m", f"must be in (0, {top['range_m']:g}], got {self.range_m!r:.40}")

    @property
    def ideal(self) -> bool:
        return (self.latency == "ticks" and self.latency_ticks == 1 and self.loss == 0 and self.loss_edge == 0
                and self.bandwidth_bps is None)

    def to_dict(self) -> dict[str, Any]:
        return {f: getattr(self, f) for f in self.__dataclass_fields__}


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
    def from_dict(cls, d: Any, where: str = "event") -> Event:
        """Inverse of ``to_dict``, checked field by field (``ConfigError`` naming the field)."""
        if not isinstance(d, dict):
            raise ConfigError(where, "must be an object")
        unknown = set(d) - {"at", "kind", "uav", "pose", "policy", "radio", "groups"}
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}", "unknown field")
        kind = d.get("kind")
        if kind not in EVENT_KINDS:
            raise ConfigError(f"{where}.kind", f"must be one of {', '.join(EVENT_KINDS)}, got {kind!r:.40}")
        at = _number(d.get("at"), f"{where}.at", 0.0, LIMITS["duration_s"])
        uav = d.get("uav")
        if uav is not None:
            uav = _integer(uav, f"{where}.uav", 0, LIMITS["uavs"])
        pose = d.get("pose")
        if pose is not None:
            if not isinstance(pose, list) or len(pose) != 3:
                raise ConfigError(f"{where}.pose", "must be [x, y, heading]")
            pose = tuple(_number(v, f"{where}.pose", -COORD_MAX, COORD_MAX) for v in pose)
        policy = d.get("policy")
        if policy is not None and (why := policy_name_problem(policy)):
            raise ConfigError(f"{where}.policy", why)
        radio = d.get("radio", {})
        if not isinstance(radio, dict):
            raise ConfigError(f"{where}.radio", "must be an object of radio settings")
        groups = d.get("groups", [])
        if not isinstance(groups, list) or not all(isinstance(g, list) and len(g) <= LIMITS["uavs"] for g in groups):
            raise ConfigError(f"{where}.groups", "must be a list of lists of UAV ids")
        return cls(at, kind, uav, pose, policy, dict(radio),
                   tuple(tuple(_integer(u, f"{where}.groups", 0, LIMITS["uavs"]) for u in g) for g in groups))


def _number(v: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(where, f"must be a finite number in [{lo:g}, {hi:g}], got {v!r:.40}")
    return float(v)


def _integer(v: Any, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(where, f"must be an integer in [{lo}, {hi}], got {v!r:.40}")
    return v


MAX_OPTIONS = 100  # options of one policy in a scenario


def _check_policy_options(options: Any, where: str = "policy") -> None:
    """A scenario's policy options: policy name → {option: bool, int, finite float or string}.
    Whether each option exists and has the right type is for the policy class to say
    (``policy.check_options``, where the class is loaded)."""
    if not isinstance(options, dict) or len(options) > 64:
        raise ConfigError(where, "policy options must map at most 64 policy names to tables of options")
    for name, table in options.items():
        if why := policy_name_problem(name):
            raise ConfigError(f"{where}.{name!s:.60}", why)
        if not isinstance(table, dict) or len(table) > MAX_OPTIONS:
            raise ConfigError(f"{where}.{name}", f"must be a table of at most {MAX_OPTIONS} options")
        for key, v in table.items():
            if not isinstance(key, str) or not key.isidentifier() or len(key) > 100:
                raise ConfigError(f"{where}.{name}", f"{key!r:.40} is not an option name")
            if type(v) not in (bool, int, float, str) or (type(v) is float and not math.isfinite(v)) or (
                    type(v) is str and len(v) > 1000):
                raise ConfigError(f"{where}.{name}.{key}", f"must be a boolean, a finite number or a short "
                                                           f"string, got {v!r:.40}")


def _policy_options(d: Any, where: str) -> dict[str, dict[str, Any]]:
    _check_policy_options(d, f"{where}.policy_options")
    return {name: dict(table) for name, table in d.items()}


def timeline_problems(events: tuple[Event, ...], uavs: int, duration_s: float | None = None) -> list[tuple[str, str]]:
    """Every mistake of a timeline, as (``events[i].field``, reason): kinds, order, time
    after the mission, UAV ids that do not exist when the event fires (spawns add the next
    id), a thaw of a UAV that is not frozen, partition groups, radio changes. The one check
    of a timeline: :class:`MissionSpec` raises the first, the scenario loader lists them all
    (and, with ``duration_s``, also events after the mission: a file's mistake, while a
    shorter ``--duration`` on the command line just ends the run before them)."""
    out: list[tuple[str, str]] = []
    last, n = -math.inf, uavs
    frozen: set[int] = set()
    for idx, ev in enumerate(events):
        where = f"events[{idx}]"
        if ev.kind not in EVENT_KINDS:
            out.append((f"{where}.kind", f"must be one of {', '.join(EVENT_KINDS)}, got {ev.kind!r:.40}"))
            continue
        if ev.at < last:
            out.append((f"{where}.at", f"events out of order: {ev.at:g} s comes after {last:g} s"))
        elif duration_s is not None and ev.at > duration_s:
            out.append((f"{where}.at", f"{ev.at:g} s is after the mission ends ({duration_s:g} s)"))
        last = max(last, ev.at)
        if ev.kind == "spawn":
            if ev.uav not in (None, n):
                out.append((f"{where}.uav", f"a spawned UAV gets the next id, {n}, not {ev.uav}"))
            n += 1
        elif ev.kind in PROCESS_KINDS:
            if ev.uav is None or not 0 <= ev.uav < n:
                out.append((f"{where}.uav", f"UAV {ev.uav} does not exist (ids 0…{n - 1} at {ev.at:g} s)"))
                continue
            if ev.kind == "freeze":
                frozen.add(ev.uav)
            elif ev.kind == "thaw":
                if ev.uav not in frozen:
                    out.append((f"{where}.uav", f"UAV {ev.uav} is not frozen at {ev.at:g} s"))
                frozen.discard(ev.uav)
        elif ev.kind == "partition":
            if len(ev.groups) < 2 or not all(ev.groups):
                out.append((f"{where}.groups", "must be at least two non-empty lists of UAV ids"))
            seen: set[int] = set()
            for g in ev.groups:
                for u in g:
                    if not 0 <= u < n:
                        out.append((f"{where}.groups", f"UAV {u} does not exist (ids 0…{n - 1} at {ev.at:g} s)"))
                    if u in seen:
                        out.append((f"{where}.groups", f"UAV {u} is in two groups"))
                    seen.add(u)
        elif ev.kind == "radio":
            unknown = set(ev.radio) - set(RadioConfig.__dataclass_fields__)
            if unknown:
                out.append((f"{where}.radio", f"unknown radio setting {sorted(unknown)[0]!r:.40}"))
            elif not ev.radio:
                out.append((where, "a radio event must change something (latency, loss, loss_edge, bandwidth, "
                                   "range)"))
            else:
                try:
                    RadioConfig(**ev.radio)
                except ConfigError as exc:
                    out.append((f"{where}.{exc.field.split('.', 1)[-1]}", exc.reason))
    return out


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
    policy_options: dict[str, dict[str, Any]] = field(default_factory=dict)  # policy name → its options
    initial: tuple[tuple[float, float, float], ...] | None = None  # explicit (x, y, φ) per UAV
    name: str = "paper"
    radio: RadioConfig = field(default_factory=RadioConfig)
    on_failure: str = "remove"  # a killed agent's UAV: "remove" (stops) or "fly_on" (last command)
    deadline_s: float = 5.0  # lockstep: how long the world waits for an agent's answer (wall s)
    events: tuple[Event, ...] = ()  # the timeline (see Event), ordered by time

    def __post_init__(self) -> None:
        if isinstance(self.uavs, bool) or not isinstance(self.uavs, int) or not 1 <= self.uavs <= LIMITS["uavs"]:
            raise ConfigError("uavs", f"must be an integer from 1 to {LIMITS['uavs']} (the limit), "
                                      f"got {self.uavs!r:.40}")
        cells = self.params.nx * self.params.ny
        if cells > LIMITS["cells"]:
            raise ConfigError("cell", f"the {self.params.area_w:g} × {self.params.area_h:g} m area in "
                                      f"{self.params.cell:g} m cells has {cells} cells, more than the limit of "
                                      f"{LIMITS['cells']} (use larger cells or a smaller area)")
        if len(self.obstacles) > LIMITS["obstacles"]:
            raise ConfigError("obstacles", f"{len(self.obstacles)} obstacles, more than the limit of "
                                           f"{LIMITS['obstacles']}")
        if len(self.events) > LIMITS["events"]:
            raise ConfigError("events", f"{len(self.events)} events, more than the limit of {LIMITS['events']}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed <= LIMITS["seed"]:
            raise ConfigError("seed", f"must be an integer in [0, 2**63], got {self.seed!r:.40}")
        if not (isinstance(self.duration_s, (int, float)) and self.duration_s > 0):
            raise ConfigError("duration", f"must be > 0 s, got {self.duration_s!r}")
        if not self.duration_s <= LIMITS["duration_s"]:
            raise ConfigError("duration", f"must be at most {LIMITS['duration_s']:g} s (the limit), "
                                          f"got {self.duration_s!r}")
        if self.duration_s < self.params.T:  # a mission of no step flies nothing, and would pass for complete
            raise ConfigError("duration", f"must be at least one tick (T = {self.params.T:g} s), "
                                          f"got {self.duration_s!r:.40}")
        if self.duration_s / self.params.T > LIMITS["ticks"]:
            raise ConfigError("duration", f"{self.duration_s:g} s of {self.params.T:g} s ticks are more than "
                                          f"{LIMITS['ticks']:g} ticks (the limit)")
        if self.stop_coverage is not None and not 0 < self.stop_coverage <= 1:
            raise ConfigError("stop_coverage", f"must be in (0, 1], got {self.stop_coverage!r}")
        if len(self.policies) not in (1, self.uavs):
            raise ConfigError("policies", f"give one policy or one per UAV ({self.uavs}), got {len(self.policies)}")
        for p in self.policies:
            if why := policy_name_problem(p):
                raise ConfigError("policy", why)
        _check_policy_options(self.policy_options)
        if self.on_failure not in ("remove", "fly_on"):
            raise ConfigError("on_failure", f"must be remove or fly_on, got {self.on_failure!r:.40}")
        if not self.deadline_s > 0:
            raise ConfigError("deadline", f"must be > 0 s, got {self.deadline_s!r}")
        problems = timeline_problems(self.events, self.uavs)
        if problems:
            raise ConfigError(*problems[0])
        if self.initial is not None and len(self.initial) != self.uavs:
            raise ConfigError("initial", f"needs one pose per UAV ({self.uavs}), got {len(self.initial)}")
        if why := name_problem(self.name):
            raise ConfigError("name", why)
        poses = [(f"initial[{i}]", q) for i, q in enumerate(self.initial or ())]
        poses += [(f"events[{i}].pose", ev.pose) for i, ev in enumerate(self.events) if ev.pose is not None]
        for where, q in poses:  # as the resolved scenario's reader takes them
            if not all(finite_number(c) and abs(c) <= COORD_MAX for c in q):
                raise ConfigError(where, f"must be finite numbers within ±{COORD_MAX:g}, got {list(q)!r:.60}")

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
            "policy_options": {k: dict(v) for k, v in self.policy_options.items()},
            "initial": [list(p) for p in self.initial] if self.initial else None,
            "obstacles": [ob.to_dict() for ob in self.obstacles],
            "params": self.params.to_dict(),
            "radio": self.radio.to_dict(),
            "on_failure": self.on_failure,
            "deadline_s": self.deadline_s,
            "events": [ev.to_dict() for ev in self.events],
        }

    #: fields of a resolved scenario besides ``to_dict``'s: how it is run and by whom
    RUN_FIELDS = ("engine", "clock", "speed", "run_id")

    @classmethod
    def from_dict(cls, d: Any, where: str = "scenario") -> MissionSpec:
        """Inverse of ``to_dict``: the resolved scenario world, agents and hosts read, from a
        file or over Zenoh. Every field is checked; a problem is a ``ConfigError`` naming it
        (``scenario.params.k_s: …``)."""
        if not isinstance(d, dict):
            raise ConfigError(where, "must be a JSON object")
        known = {"name", "uavs", "seed", "duration_s", "stop_coverage", "policies", "policy_options", "initial",
                 "obstacles", "params",
                 "radio", "on_failure", "deadline_s", "events", *cls.RUN_FIELDS}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}"[:120], "unknown field")
        for required in ("uavs", "seed", "duration_s", "params"):
            if required not in d:
                raise ConfigError(f"{where}.{required}", "missing")
        params = d["params"]
        if not isinstance(params, dict):
            raise ConfigError(f"{where}.params", "must be an object")
        bad = set(params) - set(Params.names())
        if bad:
            raise ConfigError(f"{where}.params.{sorted(bad)[0]}"[:120], "unknown parameter")
        try:
            p = Params(**params)
        except ConfigError as exc:
            raise ConfigError(f"{where}.params.{exc.field}", exc.reason) from None
        obstacles = d.get("obstacles", [])
        if not isinstance(obstacles, list) or len(obstacles) > LIMITS["obstacles"]:
            raise ConfigError(f"{where}.obstacles", f"must be a list of at most {LIMITS['obstacles']} obstacles")
        events = d.get("events", [])
        if not isinstance(events, list) or len(events) > LIMITS["events"]:
            raise ConfigError(f"{where}.events", f"must be a list of at most {LIMITS['events']} events")
        policies = d.get("policies", ["antiflock"])
        if not isinstance(policies, list) or not all(isinstance(x, str) for x in policies):
            raise ConfigError(f"{where}.policies", "must be a list of policy names")
        initial = d.get("initial")
        if initial is not None and (not isinstance(initial, list) or not all(
                isinstance(q, list) and len(q) == 3 for q in initial)):
            raise ConfigError(f"{where}.initial", "must be a list of [x, y, heading] poses")
        radio = d.get("radio", {})
        if not isinstance(radio, dict):
            raise ConfigError(f"{where}.radio", "must be an object")
        unknown = set(radio) - set(RadioConfig.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"{where}.radio.{sorted(unknown)[0]}"[:120], "unknown radio setting")
        stop = d.get("stop_coverage")
        name = d.get("name", "paper")
        try:
            return cls(
                params=p, uavs=_integer(d["uavs"], f"{where}.uavs", 1, LIMITS["uavs"]),
                seed=_integer(d["seed"], f"{where}.seed", 0, LIMITS["seed"]),
                duration_s=_number(d["duration_s"], f"{where}.duration_s", 0.0, LIMITS["duration_s"]),
                stop_coverage=None if stop is None else _number(stop, f"{where}.stop_coverage", 0.0, 1.0),
                obstacles=tuple(obstacle_from_dict(o, f"{where}.obstacles[{i}]") for i, o in enumerate(obstacles)),
                policies=tuple(policies), policy_options=_policy_options(d.get("policy_options", {}), where),
                initial=tuple(tuple(_number(c, f"{where}.initial", -COORD_MAX, COORD_MAX) for c in q)  # type: ignore[misc]
                              for q in initial) if initial else None,
                name=name, radio=RadioConfig(**radio),
                on_failure=d.get("on_failure", "remove"),
                deadline_s=_number(d.get("deadline_s", 5.0), f"{where}.deadline_s", 0.0, 3600.0),
                events=tuple(Event.from_dict(e, f"{where}.events[{i}]") for i, e in enumerate(events)))
        except ConfigError as exc:
            if exc.field.startswith(where):
                raise
            raise ConfigError(f"{where}.{exc.field}", exc.reason) from None
