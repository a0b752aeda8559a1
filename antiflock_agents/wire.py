"""The message schema: frozen dataclasses, one msgpack codec, strict validation.

Every hot-path payload is a msgpack array whose first two items are the schema
version and the message type: ``[SCHEMA_VERSION, TYPE, ...fields]`` (arrays, not maps:
smaller and faster; docs/protocol.md lists the fields in order). ``decode_*`` checks
version, type, arity, every field's type and range, finiteness, sizes, and that the
sender id in the payload matches the key it arrived on; anything else raises
:class:`ProtocolError` with the reason, which receivers count and log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack

from .beacon import Beacon
from .errors import ProtocolError

__all__ = [
    "JSON",
    "MAX_PAYLOAD",
    "MSGPACK",
    "SCHEMA_VERSION",
    "CommandMsg",
    "RadioMsg",
    "ReportMsg",
    "StatusMsg",
    "SupervisorReply",
    "SupervisorRequest",
    "TickMsg",
    "decode_command",
    "decode_radio",
    "decode_report",
    "decode_status",
    "decode_supervisor_reply",
    "decode_supervisor_request",
    "decode_tick",
    "encode",
]

SCHEMA_VERSION = 2  # 2: beacons carry the sender's command w and committed side
MSGPACK = "application/msgpack"
JSON = "application/json"
MAX_PAYLOAD = 8 * 1024 * 1024
MAX_UAV = 100_000
MAX_BEACONS = 10_000
MAX_DELTA = 4 * 1024 * 1024

T_TICK, T_COMMAND, T_STATUS, T_REPORT, T_RADIO = "tick", "cmd", "status", "report", "radio"


@dataclass(frozen=True, slots=True)
class TickMsg:
    """World → agent ``uav``: its true pose at ``tick`` and the beacons delivered to it."""

    uav: int
    tick: int
    x: float
    y: float
    phi: float
    beacons: tuple[Beacon, ...]


@dataclass(frozen=True, slots=True)
class CommandMsg:
    """Agent → world: the turn rate for ``tick`` and the radio broadcast sent at it."""

    uav: int
    tick: int
    w: float
    target_x: float
    target_y: float
    known: int  # cells the agent's map knows (for map-recovery measurement)
    beacon: Beacon


@dataclass(frozen=True, slots=True)
class StatusMsg:
    """World → everyone: ``state`` is "ready" (ticks start) or "ended" (agents exit)."""

    state: str
    tick: int
    reason: str


@dataclass(frozen=True, slots=True)
class ReportMsg:
    """Agent → world, once at exit: its final coverage map (an encoded full-map delta)."""

    uav: int
    tick: int
    digest: str
    map: bytes


@dataclass(frozen=True, slots=True)
class RadioMsg:
    """World → agent ``uav`` in realtime mode: one beacon, delivered after its radio delay."""

    uav: int
    beacon: Beacon


SUPERVISOR_ACTIONS = ("kill", "freeze", "thaw", "restart", "spawn")


@dataclass(frozen=True, slots=True)
class SupervisorRequest:
    """World → supervisor: carry out ``action`` on agent ``uav``'s process."""

    req: int
    action: str
    uav: int


@dataclass(frozen=True, slots=True)
class SupervisorReply:
    req: int
    ok: bool
    detail: str


def _beacon_list(b: Beacon) -> list[Any]:
    return [b.sender, b.tick, b.x, b.y, b.phi, b.seq, b.keyframe, list(b.resync), b.delta, b.w, b.side]


def encode(msg: TickMsg | CommandMsg | StatusMsg | ReportMsg | RadioMsg | SupervisorRequest
           | SupervisorReply) -> bytes:
    if isinstance(msg, TickMsg):
        body: list[Any] = [SCHEMA_VERSION, T_TICK, msg.uav, msg.tick, msg.x, msg.y, msg.phi,
                           [_beacon_list(b) for b in msg.beacons]]
    elif isinstance(msg, CommandMsg):
        body = [SCHEMA_VERSION, T_COMMAND, msg.uav, msg.tick, msg.w, msg.target_x, msg.target_y, msg.known,
                _beacon_list(msg.beacon)]
    elif isinstance(msg, StatusMsg):
        body = [SCHEMA_VERSION, T_STATUS, msg.state, msg.tick, msg.reason]
    elif isinstance(msg, SupervisorRequest):
        body = [SCHEMA_VERSION, "sup", msg.req, msg.action, msg.uav]
    elif isinstance(msg, SupervisorReply):
        body = [SCHEMA_VERSION, "supr", msg.req, msg.ok, msg.detail]
    elif isinstance(msg, ReportMsg):
        body = [SCHEMA_VERSION, T_REPORT, msg.uav, msg.tick, msg.digest, msg.map]
    elif isinstance(msg, RadioMsg):
        body = [SCHEMA_VERSION, T_RADIO, msg.uav, _beacon_list(msg.beacon)]
    else:  # local misuse
        raise TypeError(f"not a message: {msg!r}")
    return msgpack.packb(body, use_bin_type=True)


# --- validation -------------------------------------------------------------------


def _int(v: Any, what: str, lo: int = 0, hi: int = 2**53) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise ProtocolError(f"{what}: expected an integer in [{lo}, {hi}], got {v!r:.40}")
    return v


def _float(v: Any, what: str, bound: float = 1e9) -> float:
    if type(v) not in (int, float) or not math.isfinite(v) or abs(v) > bound:
        raise ProtocolError(f"{what}: expected a finite number, got {v!r:.40}")
    return float(v)


def _unpack(data: bytes, mtype: str, arity: int) -> list[Any]:
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    try:
        body = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True,
                               max_bin_len=MAX_DELTA, max_array_len=MAX_BEACONS * 10)
    except Exception as exc:  # msgpack raises many types; all mean malformed
        raise ProtocolError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(body, list) or len(body) < 2:
        raise ProtocolError("not an antiflock message")
    if body[0] != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {body[0]!r:.20}, expected {SCHEMA_VERSION}")
    if body[1] != mtype:
        raise ProtocolError(f"message type {body[1]!r:.20}, expected {mtype!r}")
    if len(body) != arity:
        raise ProtocolError(f"{mtype}: {len(body)} fields, expected {arity}")
    return body


def _beacon(v: Any, what: str) -> Beacon:
    if not isinstance(v, list) or len(v) != 11:
        raise ProtocolError(f"{what}: expected an 11-field beacon")
    sender = _int(v[0], f"{what}.sender", 0, MAX_UAV)
    resync = v[7]
    if not isinstance(resync, list) or len(resync) > MAX_UAV:
        raise ProtocolError(f"{what}.resync: expected a list of UAV ids")
    if type(v[6]) is not bool:
        raise ProtocolError(f"{what}.keyframe: expected a boolean")
    if not isinstance(v[8], bytes) or len(v[8]) > MAX_DELTA:
        raise ProtocolError(f"{what}.delta: expected bytes")
    return Beacon(sender, _int(v[1], f"{what}.tick"), _float(v[2], f"{what}.x"), _float(v[3], f"{what}.y"),
                  _float(v[4], f"{what}.phi", 100.0), _int(v[5], f"{what}.seq", 1),
                  v[6], tuple(_int(r, f"{what}.resync", 0, MAX_UAV) for r in resync), v[8],
                  _float(v[9], f"{what}.w", 100.0), _int(v[10], f"{what}.side", -1, 1))


def decode_tick(data: bytes, key_uav: int | None = None) -> TickMsg:
    b = _unpack(data, T_TICK, 8)
    uav = _int(b[2], "uav", 0, MAX_UAV)
    if key_uav is not None and uav != key_uav:
        raise ProtocolError(f"uav {uav} in a payload on the key of uav {key_uav}")
    if not isinstance(b[7], list) or len(b[7]) > MAX_BEACONS:
        raise ProtocolError("beacons: expected a list")
    beacons = tuple(_beacon(v, f"beacons[{i}]") for i, v in enumerate(b[7]))
    return TickMsg(uav, _int(b[3], "tick"), _float(b[4], "x"), _float(b[5], "y"), _float(b[6], "phi", 100.0),
                   beacons)


def decode_command(data: bytes, key_uav: int | None = None) -> CommandMsg:
    b = _unpack(data, T_COMMAND, 9)
    uav = _int(b[2], "uav", 0, MAX_UAV)
    if key_uav is not None and uav != key_uav:
        raise ProtocolError(f"uav {uav} in a payload on the key of uav {key_uav} (spoofed sender)")
    beacon = _beacon(b[8], "beacon")
    if beacon.sender != uav:
        raise ProtocolError(f"beacon sender {beacon.sender} differs from uav {uav} (spoofed sender)")
    return CommandMsg(uav, _int(b[3], "tick"), _float(b[4], "w", 100.0), _float(b[5], "target_x"),
                      _float(b[6], "target_y"), _int(b[7], "known", 0, 2**40), beacon)


def decode_status(data: bytes) -> StatusMsg:
    b = _unpack(data, T_STATUS, 5)
    if b[2] not in ("ready", "ended") or not isinstance(b[4], str):
        raise ProtocolError(f"status: unknown state {b[2]!r:.20}")
    return StatusMsg(b[2], _int(b[3], "tick"), b[4])


def decode_report(data: bytes, key_uav: int | None = None) -> ReportMsg:
    b = _unpack(data, T_REPORT, 6)
    uav = _int(b[2], "uav", 0, MAX_UAV)
    if key_uav is not None and uav != key_uav:
        raise ProtocolError(f"uav {uav} in a payload on the key of uav {key_uav} (spoofed sender)")
    if not isinstance(b[4], str) or len(b[4]) > 64 or not isinstance(b[5], bytes):
        raise ProtocolError("report: expected a digest string and map bytes")
    return ReportMsg(uav, _int(b[3], "tick"), b[4], b[5])


def decode_radio(data: bytes, key_uav: int | None = None) -> RadioMsg:
    b = _unpack(data, T_RADIO, 4)
    uav = _int(b[2], "uav", 0, MAX_UAV)
    if key_uav is not None and uav != key_uav:
        raise ProtocolError(f"uav {uav} in a payload on the key of uav {key_uav}")
    return RadioMsg(uav, _beacon(b[3], "beacon"))


def decode_supervisor_request(data: bytes) -> SupervisorRequest:
    b = _unpack(data, "sup", 5)
    if b[3] not in SUPERVISOR_ACTIONS:
        raise ProtocolError(f"supervisor: unknown action {b[3]!r:.20}")
    return SupervisorRequest(_int(b[2], "req"), b[3], _int(b[4], "uav", 0, MAX_UAV))


def decode_supervisor_reply(data: bytes) -> SupervisorReply:
    b = _unpack(data, "supr", 5)
    if type(b[3]) is not bool or not isinstance(b[4], str):
        raise ProtocolError("supervisor reply: expected ok (bool) and detail (str)")
    return SupervisorReply(_int(b[2], "req"), b[3], b[4][:500])
