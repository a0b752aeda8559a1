"""Every Zenoh key expression of the project, built (and parsed) in this one place.

All keys live under ``antiflock/<run-id>/`` so that two runs never hear each other.
Liveliness tokens end in the declaring session's Zenoh id (``alive/agent/3/<zid>``): Zenoh
merges tokens of one key expression, so a token per process is the only way to tell two
processes claiming one identity apart, and to see one of them die while the other lives.
See docs/protocol.md for the payload on each key; deploy/secure.py derives the router's
access-control rules from the same builders.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ParsedKey", "RunKeys", "any_run", "run_of", "valid_host", "valid_run_id", "valid_zid"]

ROOT = "antiflock"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_HOST = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")
_ZID = re.compile(r"^[0-9a-f]{1,32}$")
_UAV = re.compile(r"^(0|[1-9][0-9]{0,5})$")  # no signs, no leading zeros, at most 999 999


def valid_run_id(run_id: str) -> bool:
    return isinstance(run_id, str) and bool(_RUN_ID.match(run_id))


def valid_host(name: str) -> bool:
    return isinstance(name, str) and bool(_HOST.match(name))


def valid_zid(zid: str) -> bool:
    """A Zenoh session id as its text form prints it: up to 32 lowercase hex digits."""
    return isinstance(zid, str) and bool(_ZID.match(zid))


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """What a key of this run names. ``kind``: ``command``, ``report``, ``telemetry_<what>``
    (``agent``, ``uav``, ``swarm``, ``events``, ``coverage``, ``scenario``), ``alive_agent``,
    ``alive_world``, ``alive_supervisor``; ``uav``, ``host`` and ``zid`` where the key has them."""

    kind: str
    uav: int | None = None
    host: str | None = None
    zid: str | None = None


@dataclass(frozen=True, slots=True)
class RunKeys:
    run: str

    def __post_init__(self) -> None:
        if not valid_run_id(self.run):
            raise ValueError(f"run id must match {_RUN_ID.pattern}, got {self.run!r:.80}")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.run}"

    # world → agent i: pose and delivered radio beacons for one tick (msgpack)
    def tick(self, uav: int) -> str:
        return f"{self.base}/world/tick/{uav}"

    # world → agent i, realtime mode: one delayed radio beacon (msgpack)
    def radio(self, uav: int) -> str:
        return f"{self.base}/world/radio/{uav}"

    # world → everyone: lifecycle (msgpack): ready, ended
    @property
    def world_status(self) -> str:
        return f"{self.base}/world/status"

    # world queryable: the run's resolved scenario (JSON), for agents and hosts without a copy
    @property
    def world_scenario(self) -> str:
        return f"{self.base}/world/scenario"

    # agent i → world: turn-rate command and radio broadcast for one tick (msgpack)
    def command(self, uav: int) -> str:
        return f"{self.base}/agent/{uav}/command"

    @property
    def all_commands(self) -> str:
        return f"{self.base}/agent/*/command"

    # agent i → world, once at exit: final map (msgpack)
    def report(self, uav: int) -> str:
        return f"{self.base}/agent/{uav}/report"

    @property
    def all_reports(self) -> str:
        return f"{self.base}/agent/*/report"

    # world → supervisors: act on an agent process (msgpack); supervisor → world: the outcome
    @property
    def supervisor_request(self) -> str:
        return f"{self.base}/supervisor/request"

    @property
    def supervisor_reply(self) -> str:
        return f"{self.base}/supervisor/reply"

    # liveliness tokens, one per process: <role>/<id>/<zid>
    def world_alive(self, zid: str) -> str:
        return f"{self.base}/alive/world/{zid}"

    @property
    def all_worlds_alive(self) -> str:
        return f"{self.base}/alive/world/*"

    def agent_alive(self, uav: int, zid: str) -> str:
        return f"{self.base}/alive/agent/{uav}/{zid}"

    def agent_alive_any(self, uav: int) -> str:
        return f"{self.base}/alive/agent/{uav}/*"

    @property
    def all_agents_alive(self) -> str:
        return f"{self.base}/alive/agent/*/*"

    def supervisor_alive(self, host: str, zid: str) -> str:
        return f"{self.base}/alive/supervisor/{host}/{zid}"

    def supervisor_alive_any(self, host: str) -> str:
        return f"{self.base}/alive/supervisor/{host}/*"

    @property
    def all_supervisors_alive(self) -> str:
        return f"{self.base}/alive/supervisor/*/*"

    @property
    def all_alive(self) -> str:
        return f"{self.base}/alive/**"

    # telemetry for people and stock tools (JSON)
    @property
    def telemetry_swarm(self) -> str:
        return f"{self.base}/telemetry/swarm"

    def telemetry_uav(self, uav: int) -> str:
        return f"{self.base}/telemetry/uav/{uav}"

    @property
    def telemetry_coverage(self) -> str:
        return f"{self.base}/telemetry/coverage"

    @property
    def telemetry_scenario(self) -> str:
        return f"{self.base}/telemetry/scenario"

    def telemetry_agent(self, uav: int) -> str:
        return f"{self.base}/telemetry/agent/{uav}"

    @property
    def all_agent_telemetry(self) -> str:
        return f"{self.base}/telemetry/agent/*"

    @property
    def telemetry_events(self) -> str:
        return f"{self.base}/telemetry/events"

    @property
    def telemetry_all(self) -> str:
        return f"{self.base}/telemetry/**"

    # -- parsing -------------------------------------------------------------------------

    def parse(self, key: str) -> ParsedKey | None:
        """What a key of this run names, or None for anything else (another run, an unknown
        shape, an id that is not canonical: ``03``, ``-1``, ``1e3``, a 7-digit number)."""
        prefix = self.base + "/"
        if not isinstance(key, str) or len(key) > 256 or not key.startswith(prefix):
            return None
        parts = key[len(prefix):].split("/")
        if len(parts) == 3 and parts[0] == "agent" and parts[2] in ("command", "report") and _UAV.match(parts[1]):
            return ParsedKey(parts[2], uav=int(parts[1]))
        if len(parts) == 3 and parts[0] == "telemetry" and parts[1] in ("agent", "uav") and _UAV.match(parts[2]):
            return ParsedKey(f"telemetry_{parts[1]}", uav=int(parts[2]))
        if len(parts) == 2 and parts[0] == "telemetry" and parts[1] in ("swarm", "events", "coverage", "scenario"):
            return ParsedKey(f"telemetry_{parts[1]}")
        if parts[0] != "alive":
            return None
        if len(parts) == 3 and parts[1] == "world" and _ZID.match(parts[2]):
            return ParsedKey("alive_world", zid=parts[2])
        if len(parts) == 4 and parts[1] == "agent" and _UAV.match(parts[2]) and _ZID.match(parts[3]):
            return ParsedKey("alive_agent", uav=int(parts[2]), zid=parts[3])
        if len(parts) == 4 and parts[1] == "supervisor" and _HOST.match(parts[2]) and _ZID.match(parts[3]):
            return ParsedKey("alive_supervisor", host=parts[2], zid=parts[3])
        return None


def run_of(key: str) -> str | None:
    """The run id of an ``antiflock/<run>/…`` key, or None (for monitors following any run)."""
    parts = key.split("/", 2) if isinstance(key, str) and len(key) <= 256 else []
    return parts[1] if len(parts) == 3 and parts[0] == ROOT and valid_run_id(parts[1]) else None


def any_run(run: str | None = None) -> RunKeys:
    """Keys of run ``run``, or, for None, patterns over every run (``antiflock/*/…``) for
    monitors and the router's access-control rules (never parsed against)."""
    if run is not None:
        return RunKeys(run)
    keys = object.__new__(RunKeys)
    object.__setattr__(keys, "run", "*")  # the wildcard is not a run id: bypass the check
    return keys
