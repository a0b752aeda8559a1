"""Scenario files (TOML): load, validate, report every mistake at once.

``load_scenario(path)`` returns a :class:`Scenario` (a :class:`MissionSpec` plus how to
run it) or raises :class:`ScenarioError`, whose message lists every problem as
``FILE: key.path: reason``. Nothing is started when a file has a mistake. The format is
documented in docs/scenarios.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from antiflock_agents.core import check_policies
from antiflock_agents.errors import ConfigError, ScenarioError
from antiflock_agents.geometry import MAX_VERTICES, Circle, Grid, Obstacle, Polygon, Rect
from antiflock_agents.mission import EVENT_KINDS, LIMITS, Event, MissionSpec, timeline_problems
from antiflock_agents.params import Params
from antiflock_agents.policy import policy_name_problem

from .settings import Change, apply_settings, canonical, check, parse_latency, radio_event_changes

__all__ = ["MAX_FILE_BYTES", "MAX_SPEED", "Scenario", "ScenarioError", "load_scenario", "parse_latency", "preflight",
           "read_toml"]


#: the largest scenario (or experiment) file read: anything bigger is a mistake, not a mission
MAX_FILE_BYTES = 1024 * 1024
#: the fastest a realtime run may be asked to go (simulated seconds per wall second)
MAX_SPEED = 1000.0
#: the largest integer a file may hold (msgpack's 64 bits; every setting is far below, a seed at most 2**63)
MAX_INTEGER = 2**64 - 1


def preflight(spec: MissionSpec, *, policies: bool = True) -> None:
    """What only flying the mission would otherwise find out, checked before anything
    starts: a cell is left to cover, the swarm can be placed (outside obstacles, d_o
    apart), and (``policies``) every policy loads, takes its options and answers its first
    tick with a Decision (:func:`~antiflock_agents.core.check_policies`). Raises
    ``ConfigError`` naming the field."""
    from sim_world.initial import initial_poses
    from sim_world.metrics import GroundTruth

    truth = GroundTruth(spec.params, Grid.from_params(spec.params), spec.obstacles, spec.uavs)
    if not truth.coverable.any():
        raise ConfigError("obstacles", "cover the whole area: no cell is left to cover")
    if spec.initial is None:
        try:
            initial_poses(spec.params, spec.uavs, spec.seed, spec.obstacles)
        except ValueError as exc:
            raise ConfigError("uavs", str(exc)) from None
    if policies:
        check_policies(spec)


@dataclass(frozen=True, slots=True)
class Scenario:
    spec: MissionSpec
    engine: str = "zenoh"
    clock: str = "lockstep"
    speed: float = 1.0
    description: str = ""
    path: str = ""


_TOP = {"name", "description", "seed", "mission", "run", "uavs", "params", "obstacles", "radio", "events", "policy"}
_MISSION = {"area", "cell", "duration", "stop_coverage", "on_failure"}
_RUN = {"engine", "clock", "speed", "deadline"}
_UAVS = {"count", "policy", "policies", "initial"}
_RADIO = {"range", "latency", "loss", "loss_edge", "bandwidth", "queue"}
_PARAMS = {f.name for f in fields(Params)} - {"area_w", "area_h", "cell"}
_EVENT_KEYS = {"kill": {"uav"}, "freeze": {"uav"}, "thaw": {"uav"}, "restart": {"uav"},
               "spawn": {"pose", "policy"}, "radio": _RADIO - {"queue"}, "partition": {"groups"}, "heal": set()}


class _Checker:
    def __init__(self) -> None:
        self.problems: list[tuple[str, str]] = []

    def bad(self, key: str, why: str) -> None:
        self.problems.append((key, why))

    def keys(self, table: Any, allowed: set[str], where: str) -> dict[str, Any]:
        if not isinstance(table, dict):
            self.bad(where, f"must be a table, got {type(table).__name__}")
            return {}
        for k in table:
            if k not in allowed:
                self.bad(f"{where}.{k}" if where else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")
        return table

    def number(self, table: dict[str, Any], key: str, where: str, default: float | None, *,
               lo: float | None = None, hi: float | None = None, lo_open: bool = False,
               integer: bool = False) -> Any:
        if key not in table:
            return default
        v = table[key]
        path = f"{where}.{key}" if where else key
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            self.bad(path, f"must be {'an integer' if integer else 'a number'}, got {v!r}")
            return default
        if not math.isfinite(v):
            self.bad(path, f"must be finite, got {v!r}")
            return default
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.bad(path, f"must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
            return default
        if hi is not None and v > hi:
            self.bad(path, f"must be <= {hi:g}, got {v!r}")
            return default
        return v

    def choice(self, table: dict[str, Any], key: str, where: str, default: str, options: tuple[str, ...]) -> str:
        if key not in table:
            return default
        v = table[key]
        if v not in options:
            self.bad(f"{where}.{key}" if where else key, f"must be one of {', '.join(options)}, got {v!r}")
            return default
        return str(v)

    def point(self, v: Any, path: str, n: int = 2) -> tuple[float, ...] | None:
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
            self.bad(path, f"must be a list of {n} numbers, got {v!r}")
            return None
        return tuple(float(c) for c in v)


def _obstacle(c: _Checker, ob: Any, where: str) -> Obstacle | None:
    if not isinstance(ob, dict):
        c.bad(where, "must be a table")
        return None
    kind = ob.get("type")
    allowed = {"circle": {"type", "center", "radius"}, "rect": {"type", "center", "size", "min", "max"},
               "polygon": {"type", "vertices"}}
    if kind not in allowed:
        c.bad(f"{where}.type", f"must be circle, rect or polygon, got {kind!r}")
        return None
    c.keys(ob, allowed[kind], where)
    try:
        if kind == "circle":
            centre = c.point(ob.get("center"), f"{where}.center")
            r = c.number(ob, "radius", where, None, lo=0.0, lo_open=True)
            if "radius" not in ob:
                c.bad(f"{where}.radius", "missing")
            return Circle(centre[0], centre[1], float(r)) if centre and r else None
        if kind == "rect":
            if "min" in ob or "max" in ob:
                lo, hi = c.point(ob.get("min"), f"{where}.min"), c.point(ob.get("max"), f"{where}.max")
                return Rect(lo[0], lo[1], hi[0], hi[1]) if lo and hi else None
            centre, size = c.point(ob.get("center"), f"{where}.center"), c.point(ob.get("size"), f"{where}.size")
            return Rect.centred(centre[0], centre[1], size[0], size[1]) if centre and size else None
        verts = ob.get("vertices")
        if not isinstance(verts, list) or not 3 <= len(verts) <= MAX_VERTICES:
            c.bad(f"{where}.vertices", f"must be a list of 3 to {MAX_VERTICES} (the limit) [x, y] points")
            return None
        pts = [c.point(v, f"{where}.vertices[{i}]") for i, v in enumerate(verts)]
        return Polygon(tuple(p for p in pts if p)) if all(pts) else None  # type: ignore[misc]
    except ConfigError as exc:  # the obstacle's own check: "obstacle.min" is this one's "min"
        c.bad(where + exc.field.removeprefix("obstacle"), exc.reason)
        return None


def _events(c: _Checker, raw: Any, n0: int, duration: float) -> tuple[Event, ...]:
    """The timeline: each table read into an :class:`Event` (its fields' types checked here);
    what the events mean together — order, ids, freezes, groups, radio changes — is
    checked by the one timeline check, :func:`timeline_problems`."""
    if not isinstance(raw, list):
        c.bad("events", "must be an array of tables ([[events]])")
        return ()
    if len(raw) > LIMITS["events"]:
        c.bad("events", f"{len(raw)} events, more than the limit of {LIMITS['events']}")
        return ()
    out: list[Event] = []
    index: list[int] = []  # out[k] came from raw[index[k]]
    n = n0
    for idx, e in enumerate(raw):
        where = f"events[{idx}]"
        if not isinstance(e, dict):
            c.bad(where, "must be a table")
            continue
        kind = e.get("kind")
        if kind not in EVENT_KINDS:
            c.bad(f"{where}.kind", f"must be one of {', '.join(EVENT_KINDS)}, got {kind!r}")
            continue
        c.keys(e, {"at", "kind"} | _EVENT_KEYS[kind], where)
        if "at" not in e:
            c.bad(f"{where}.at", "missing: the simulated time, in seconds")
            continue
        at = c.number(e, "at", where, None, lo=0.0)
        if at is None:
            continue
        ev: Event | None = None
        if kind in ("kill", "freeze", "thaw", "restart"):
            if "uav" not in e:
                c.bad(f"{where}.uav", "missing")
                continue
            uav = c.number(e, "uav", where, None, lo=0, integer=True)
            if uav is not None:
                ev = Event(float(at), kind, uav)
        elif kind == "spawn":
            pose = None
            if "pose" in e:
                p = c.point(e["pose"], f"{where}.pose", 3)
                pose = (p[0], p[1], math.radians(p[2])) if p else None
            policy = e.get("policy")
            if policy is not None and (why := policy_name_problem(policy)):
                c.bad(f"{where}.policy", why)
                policy = None
            ev = Event(float(at), kind, n, pose, policy)
            n += 1
        elif kind == "radio":
            changes, problems = radio_event_changes({k: v for k, v in e.items() if k not in ("at", "kind")})
            for key, why in problems:
                c.bad(f"{where}.{key}", why)
            if not problems:
                ev = Event(float(at), kind, radio=changes)
        elif kind == "partition":
            groups = e.get("groups")
            if not (isinstance(groups, list) and all(isinstance(g, list) and all(type(u) is int for u in g)
                                                    for g in groups)):
                c.bad(f"{where}.groups", "must be at least two non-empty lists of UAV ids")
                continue
            ev = Event(float(at), kind, groups=tuple(tuple(g) for g in groups))
        else:
            ev = Event(float(at), kind)
        if ev is not None:
            out.append(ev)
            index.append(idx)
    for key, why in timeline_problems(tuple(out), n0, duration):  # renumbered to the file's own tables
        k = int(key[len("events["):key.index("]")])
        c.bad(f"events[{index[k]}]{key[key.index(']') + 1:]}", why)
    return tuple(out)


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file as a table: at most :data:`MAX_FILE_BYTES`, UTF-8, valid TOML; anything
    else is a :class:`ScenarioError` naming the file and the problem."""
    from sim_world.recording import read_regular

    name = str(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(name, [("(file)", f"{size} bytes, more than the limit of {MAX_FILE_BYTES}")])
        data = read_regular(path, MAX_FILE_BYTES)  # a FIFO or a device is refused, not waited on
    except OSError as exc:
        raise ScenarioError(name, [("(file)", f"cannot read: {exc.strerror}")]) from None
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError(name, [("(file)", f"more than the limit of {MAX_FILE_BYTES} bytes")])
    try:
        table = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(name, [("(file)", f"not UTF-8 text (byte {exc.start}): is it a TOML file?")]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(name, [("(syntax)", str(exc))]) from None
    except RecursionError:
        raise ScenarioError(name, [("(syntax)", "nested too deeply")]) from None
    except ValueError as exc:  # an integer of more digits than Python converts
        why = "an integer of more than 4300 digits" if "integer string conversion" in str(exc) else str(exc)[:120]
        raise ScenarioError(name, [("(syntax)", why)]) from None
    if (where := _huge_integer(table)) is not None:
        raise ScenarioError(name, [(where, f"an integer beyond ±{MAX_INTEGER}")])
    return table


def _huge_integer(table: dict[str, Any]) -> str | None:
    """The key path of the first integer beyond ±:data:`MAX_INTEGER` in a parsed file, if
    any (a float conversion of one raises OverflowError, far from where it was read)."""
    stack: list[tuple[str, Any]] = [("", table)]
    while stack:
        where, v = stack.pop()
        if type(v) is int and abs(v) > MAX_INTEGER:
            return where or "(file)"
        if isinstance(v, dict):
            stack += [(f"{where}.{k}" if where else str(k), x) for k, x in reversed(v.items())]
        elif isinstance(v, list):
            stack += [(f"{where}[{i}]", x) for i, x in reversed(list(enumerate(v)))]
    return None


def _settings(c: _Checker, table: dict[str, Any], section: str, only: set[str] | None = None) -> list[Change]:
    """The (user name, value) changes of a table, each checked by the schema (deploy/settings.py);
    every bad one is a problem under its own key."""
    out: list[Change] = []
    for key, value in table.items():
        if only is not None and key not in only:
            continue
        name = f"{section}.{key}"
        try:
            check(canonical(name), value)  # each bad value named on its own
            out.append((name, value))
        except ConfigError as exc:
            c.bad(name, "unknown key" if "not a setting" in exc.reason else exc.reason)
    return out


def load_scenario(path: str | Path, *, load_policies: bool = True) -> Scenario:
    """A scenario file, checked whole (every problem as ``FILE: key: reason``).
    ``load_policies``: also load every policy it names and check their options and first decision (a world
    that only relays their beacons need not have a plug-in installed: False)."""
    path = Path(path)
    name = str(path)
    raw = read_toml(path)
    c = _Checker()
    c.keys(raw, _TOP, "")
    run = c.keys(raw.get("run", {}), _RUN, "run")
    uavs = c.keys(raw.get("uavs", {}), _UAVS, "uavs")
    # the mission's own settings, through the one schema (names, aliases, checks)
    changes: list[Change] = []
    for section in ("mission", "params", "radio"):
        table = raw.get(section, {})
        if not isinstance(table, dict):
            c.bad(section, f"must be a table, got {type(table).__name__}")
            continue
        changes += _settings(c, table, section)
    changes += _settings(c, uavs, "uavs", {"count", "policy"})
    changes += _settings(c, run, "run", {"deadline"})
    seed = c.number(raw, "seed", "", 1, lo=0, integer=True)
    values = {canonical(k).name: check(canonical(k), v) for k, v in changes}
    duration = values.get("duration_s", 1200.0)
    engine = c.choice(run, "engine", "run", "zenoh", ("zenoh", "inproc"))
    clock = c.choice(run, "clock", "run", "lockstep", ("lockstep", "realtime"))
    speed = c.number(run, "speed", "run", 1.0, lo=0.0, lo_open=True, hi=MAX_SPEED)

    count = values.get("uavs", 5)
    if count > LIMITS["uavs"]:
        c.bad("uavs.count", f"must be <= {LIMITS['uavs']} (the limit), got {count}")
        count = 5
    default_policy = values.get("policy", "antiflock")
    policies = [default_policy] * count
    per = uavs.get("policies", {})
    if not isinstance(per, dict):
        c.bad("uavs.policies", 'must be a table of "id" = "policy"')
        per = {}
    for k, v in per.items():
        if not (k.isascii() and k.isdecimal() and k == str(int(k)) and int(k) < count):  # "01" is not an id
            c.bad(f"uavs.policies.{k}", f"UAV {k} does not exist (ids 0…{count - 1})")
        elif why := policy_name_problem(v):
            c.bad(f"uavs.policies.{k}", why)
        else:
            policies[int(k)] = v
    initial = None
    if "initial" in uavs:
        init = uavs["initial"]
        if not isinstance(init, list) or len(init) != count:
            c.bad("uavs.initial", f"must list one [x, y, heading_deg] per UAV ({count})")
        else:
            pts = [c.point(p, f"uavs.initial[{i}]", 3) for i, p in enumerate(init)]
            if all(pts):
                initial = tuple((p[0], p[1], math.radians(p[2])) for p in pts if p)

    obstacles: list[Obstacle] = []
    obs_raw = raw.get("obstacles", [])
    if not isinstance(obs_raw, list):
        c.bad("obstacles", "must be an array of tables ([[obstacles]])")
        obs_raw = []
    elif len(obs_raw) > LIMITS["obstacles"]:
        c.bad("obstacles", f"{len(obs_raw)} obstacles, more than the limit of {LIMITS['obstacles']}")
        obs_raw = []
    for i, ob in enumerate(obs_raw):
        o = _obstacle(c, ob, f"obstacles[{i}]")
        if o is not None:
            obstacles.append(o)
    events = _events(c, raw.get("events", []), count, float(duration))
    for key, v in (("name", raw.get("name", path.stem)), ("description", raw.get("description", ""))):
        if not isinstance(v, str):
            c.bad(key, f"must be a string, got {v!r}")
    options = raw.get("policy", {})
    if not isinstance(options, dict) or not all(isinstance(v, dict) for v in options.values()):
        c.bad("policy", 'must hold one table of options per policy: [policy.NAME] (quote a name with dots or a '
                        'colon: [policy."pkg.mod:Class"])')
        options = {}
    if c.problems:
        raise ScenarioError(name, c.problems)
    try:
        base = MissionSpec(seed=int(seed), obstacles=tuple(obstacles), name=str(raw.get("name", path.stem)),
                           uavs=count, policies=tuple(policies) if len(set(policies)) > 1 else (default_policy,),
                           initial=initial)
        base = replace(base, policy_options={k: dict(v) for k, v in options.items()})
    except ConfigError as exc:
        raise ScenarioError(name, [(exc.field, exc.reason)]) from None
    try:
        spec = apply_settings(base, [(k, v) for k, v in changes if canonical(k).name not in ("uavs", "policy")])
        spec = replace(spec, events=events)  # checked against the final swarm and duration
        preflight(spec, policies=load_policies)
    except ConfigError as exc:
        field = exc.field
        if field == "policy" or field.startswith("policies."):
            field = f"uavs.{field}"
        raise ScenarioError(name, [(field, exc.reason)]) from None
    return Scenario(spec, engine, clock, float(speed), str(raw.get("description", "")), name)
