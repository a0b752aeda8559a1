"""Every Zenoh key expression of the project, built in this one place.

All keys live under ``antiflock/<run-id>/`` so that two runs never hear each other.
See docs/protocol.md for the payload on each key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["RunKeys", "valid_run_id"]

ROOT = "antiflock"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def valid_run_id(run_id: str) -> bool:
    return bool(_RUN_ID.match(run_id))


@dataclass(frozen=True, slots=True)
class RunKeys:
    run: str

    def __post_init__(self) -> None:
        if not valid_run_id(self.run):
            raise ValueError(f"run id must match {_RUN_ID.pattern}, got {self.run!r}")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.run}"

    # world → agent i: pose and delivered radio beacons for one tick (msgpack)
    def tick(self, uav: int) -> str:
        return f"{self.base}/world/tick/{uav}"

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

    # world → agent i, realtime mode: one delayed radio beacon (msgpack)
    def radio(self, uav: int) -> str:
        return f"{self.base}/world/radio/{uav}"

    # world → supervisor: act on an agent process (msgpack); supervisor → world: the outcome
    @property
    def supervisor_request(self) -> str:
        return f"{self.base}/supervisor/request"

    @property
    def supervisor_reply(self) -> str:
        return f"{self.base}/supervisor/reply"

    def supervisor_alive(self, host: str) -> str:
        return f"{self.base}/alive/supervisor/{host}"

    @property
    def all_supervisors_alive(self) -> str:
        return f"{self.base}/alive/supervisor/*"

    # liveliness tokens
    def agent_alive(self, uav: int) -> str:
        return f"{self.base}/alive/agent/{uav}"

    @property
    def all_agents_alive(self) -> str:
        return f"{self.base}/alive/agent/*"

    @property
    def world_alive(self) -> str:
        return f"{self.base}/alive/world"

    # world → everyone: lifecycle (msgpack): ready, ended
    @property
    def world_status(self) -> str:
        return f"{self.base}/world/status"

    # world queryable: the run's resolved scenario (JSON), for agents and hosts without a copy
    @property
    def world_scenario(self) -> str:
        return f"{self.base}/world/scenario"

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

    @staticmethod
    def uav_of(key: str, kind: str) -> int | None:
        """The UAV id in an ``agent/<id>/command`` or ``alive/agent/<id>`` key, else None."""
        parts = key.split("/")
        try:
            if kind in ("command", "report") and len(parts) == 5 and parts[2] == "agent" and parts[4] == kind:
                return int(parts[3])
            if kind == "telemetry" and len(parts) == 5 and parts[2] == "telemetry" and parts[3] == "agent":
                return int(parts[4])
            if kind == "alive" and len(parts) == 5 and parts[2] == "alive" and parts[3] == "agent":
                return int(parts[4])
        except ValueError:
            return None
        return None
