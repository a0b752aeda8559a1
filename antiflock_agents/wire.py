"""The message schema: frozen dataclasses, one msgpack codec, strict validation.

Every hot-path payload is a msgpack array whose first two items are the schema
version and the message type: ``[SCHEMA_VERSION, TYPE, ...fields]`` (arrays, not maps:
smaller and faster; docs/protocol.md lists the fields in order). ``decode_*`` checks
size, version, type, arity, every field's type and range, finiteness, that the sender id
in the payload matches the key it arrived on, and the Zenoh ids that say which process
sent it (``world`` in the world's messages, ``agent`` in an agent's); anything else
raises :class:`ProtocolError` whose ``reason`` is a short category without payload values
(receivers count by it, so the number of distinct reasons stays bounded).

JSON payloads (agent telemetry, the scenario answer) go through :func:`decode_json`:
bounded size, no ``NaN``/``Infinity``, no nesting deep enough to exhaust the stack, and
agent telemetry through a field-by-field schema (:func:`decode_agent_telemetry`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .beacon import Beacon
from .errors import ProtocolError
from .keys import valid_host, valid_zid

__all__ = [
    "AGE_OVERFLOW",
    "JSON",
    "MAX_PAYLOAD",
    "MAX_TELEMETRY",
    "MSGPACK",
    "RADIO_BATCH_BYTES",
    "SCHEMA_VERSION",
    "SUPERVISOR_ACTIONS",
    "CommandMsg",
    "RadioMsg",
    "ReportMsg",
    "StatusMsg",
    "SupervisorReply",
    "SupervisorRequest",
    "TickMsg",
    "decode_agent_telemetry",
    "decode_command",
    "decode_json",
    "decode_payload",
    "decode_radio",
    "decode_report",
    "decode_status",
    "decode_supervisor_reply",
    "decode_supervisor_request",
    "decode_tick",
    "encode",
    "encode_payload",
    "encode_radio",
    "encode_tick",
    "pack_beacon",
]

# 8: a dense delta may be sent as runs of equal ages (form 0x04); 7: a radio message carries
# every beacon one timer delivers to its UAV (a list) and the tick
# they are heard at, and realtime ticks carry the beacons arriving as they start; 6: the final
# report carries the agent's neighbour-age histogram; 5: a dense delta is sent as
# ages (form 0x03); 4: beacons carry a custom payload; 3: messages name the sending (or bound)
# process by its Zenoh id
SCHEMA_VERSION = 8
MSGPACK = "application/msgpack"
JSON = "application/json"
MAX_PAYLOAD = 8 * 1024 * 1024  # any msgpack message
MAX_UAV = 100_000
MAX_BEACONS = 10_000
RADIO_BATCH_BYTES = 1024 * 1024  # a world starts another radio message to the same UAV beyond this
MAX_DELTA = 4 * 1024 * 1024
MAX_TICK = 2**40  # far beyond any mission; keeps stamps (tick + 1) inside uint32 only with the mission's own bound
MAX_TELEMETRY = 16 * 1024  # one agent's JSON telemetry
MAX_REASONS = 64  # rejected_reasons entries an agent may report
MAX_CUSTOM = 65536  # a beacon's custom payload on the wire (the mission's params.payload_cap is the real cap)
MAX_PAYLOAD_DEPTH = 16  # nesting of a custom payload
AGE_OVERFLOW = 256  # neighbour-age histograms: one bin per age 0 … 255 ticks, then one for older poses

T_TICK, T_COMMAND, T_STATUS, T_REPORT, T_RADIO = "tick", "cmd", "status", "report", "radio"
T_SUP, T_SUP_REPLY = "sup", "supr"
STATES = ("ready", "ended")


@dataclass(frozen=True, slots=True)
class TickMsg:
    """World ``world`` → agent ``uav``: its true pose at ``tick`` and the beacons delivered to
    it; ``agent`` is the process the world expects the answer from (another process holding
    the same id learns from it that it was not admitted)."""

    uav: int
    tick: int
    x: float
    y: float
    phi: float
    beacons: tuple[Beacon, ...]
    world: str
    agent: str
    realtime: bool = False  # the world's clock: in lockstep, beacons arrive only inside ticks


@dataclass(frozen=True, slots=True)
class CommandMsg:
    """Agent process ``agent`` → world: the turn rate for ``tick`` and the radio broadcast sent at it."""

    uav: int
    tick: int
    w: float
    target_x: float
    target_y: float
    known: int  # cells the agent's map knows (for map-recovery measurement)
    beacon: Beacon
    agent: str


@dataclass(frozen=True, slots=True)
class StatusMsg:
    """World → everyone: ``state`` is "ready" (ticks start) or "ended" (agents exit)."""

    state: str
    tick: int
    reason: str
    world: str


@dataclass(frozen=True, slots=True)
class ReportMsg:
    """Agent → world, once at exit: its final coverage map (an encoded full-map delta) and the
    ages of the neighbour poses its decisions were given (``AgentStats.neighbour_ages`` without
    its trailing zeros, and their exact sum)."""

    uav: int
    tick: int
    digest: str
    map: bytes
    agent: str
    ages: tuple[int, ...] = ()
    age_sum: int = 0


@dataclass(frozen=True, slots=True)
class RadioMsg:
    """World → agent ``uav`` in realtime mode: the beacons whose radio delay ends at one
    instant between two ticks (one timer of the world), in the order they were sent, to be
    heard at ``tick``, the first tick starting after they arrive."""

    uav: int
    tick: int
    beacons: tuple[Beacon, ...]
    world: str


SUPERVISOR_ACTIONS = ("kill", "freeze", "thaw", "restart", "spawn")


@dataclass(frozen=True, slots=True)
class SupervisorRequest:
    """World → supervisor: carry out ``action`` on agent ``uav``'s process, as the scenario's
    event number ``event`` (its index in the timeline) asks."""

    req: int
    action: str
    uav: int
    event: int
    world: str


@dataclass(frozen=True, slots=True)
class SupervisorReply:
    req: int
    ok: bool
    detail: str
    host: str
    supervisor: str  # the replying supervisor's Zenoh id


def _beacon_list(b: Beacon) -> list[Any]:
    return [b.sender, b.tick, b.x, b.y, b.phi, b.seq, b.keyframe, list(b.resync), b.delta, b.w, b.side, b.payload]


# --- custom payloads (docs/api.md, docs/protocol.md) --------------------------------


def _payload_problem(v: Any, depth: int) -> str | None:
    if v is None or type(v) in (bool, bytes):
        return None
    if type(v) is int:
        return None if -2**63 <= v < 2**64 else "an integer outside msgpack's 64 bits"
    if type(v) is str:
        try:
            v.encode("utf-8")
        except UnicodeEncodeError:
            return "a string that is not valid Unicode"
        return None
    if type(v) is float:
        return None if math.isfinite(v) else "a non-finite number"
    if depth >= MAX_PAYLOAD_DEPTH:
        return f"nested deeper than {MAX_PAYLOAD_DEPTH}"
    if type(v) in (list, tuple):
        for x in v:
            why = _payload_problem(x, depth + 1)
            if why:
                return why
        return None
    if type(v) is dict:
        for k, x in v.items():
            if type(k) not in (str, int):
                return "a map key that is not a string or an integer"
            why = _payload_problem(k, depth + 1) or _payload_problem(x, depth + 1)
            if why:
                return why
        return None
    return f"an unsupported type ({type(v).__name__})"


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError("extension type")


def decode_payload(data: bytes, cap: int) -> Any:
    """A beacon's custom payload: ``b""`` is none (None); otherwise at most ``cap`` bytes of
    msgpack holding only None, bools, integers, finite floats, strings, bytes, lists and
    maps with string or integer keys, nested at most :data:`MAX_PAYLOAD_DEPTH` deep, and
    nothing after it. Anything else is a :class:`ProtocolError` (reason ``payload: …``)."""
    if not data:
        return None
    if len(data) > cap:
        raise ProtocolError(f"payload: {len(data)} bytes exceed the cap of {cap}", "payload: over the cap")
    try:
        v = msgpack.unpackb(data, raw=False, strict_map_key=False, ext_hook=_no_ext, timestamp=0)
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as exc:  # ExtraData is a ValueError
        raise ProtocolError(f"payload: not msgpack ({type(exc).__name__})", "payload: not msgpack") from None
    why = _payload_problem(v, 0)
    if why:
        raise ProtocolError(f"payload: holds {why}", f"payload: holds {why.split(' (')[0]}")
    return v


def _plain(v: Any, depth: int = 0) -> Any:
    """numpy scalars (what a grid or an argmin hands a policy) as the Python numbers they
    are; containers walked, at most as deep as a payload may be."""
    if isinstance(v, np.generic):
        return v.item()
    if depth < MAX_PAYLOAD_DEPTH:
        if type(v) in (list, tuple):
            return [_plain(x, depth + 1) for x in v]
        if type(v) is dict:
            return {_plain(k, depth + 1): _plain(x, depth + 1) for k, x in v.items()}
    return v


def encode_payload(value: Any, cap: int) -> bytes:
    """The bytes a policy's payload travels as (``b""`` for None), checked as a receiver
    will check them: :class:`ProtocolError` (reason ``payload: …``) if it cannot be sent."""
    if value is None:
        return b""
    value = _plain(value)
    why = _payload_problem(value, 0)
    if why:
        raise ProtocolError(f"payload: holds {why}", f"payload: holds {why.split(' (')[0]}")
    try:
        data: bytes = msgpack.packb(value, use_bin_type=True)
    except (OverflowError, ValueError, TypeError) as exc:  # what the checks above did not foresee
        raise ProtocolError(f"payload: not msgpack-able ({type(exc).__name__})", "payload: not msgpack-able") \
            from None
    if len(data) > cap:
        raise ProtocolError(f"payload: {len(data)} bytes exceed the cap of {cap}", "payload: over the cap")
    return data


def encode(msg: TickMsg | CommandMsg | StatusMsg | ReportMsg | RadioMsg | SupervisorRequest
           | SupervisorReply) -> bytes:
    if isinstance(msg, TickMsg):
        body: list[Any] = [SCHEMA_VERSION, T_TICK, msg.uav, msg.tick, msg.x, msg.y, msg.phi,
                           [_beacon_list(b) for b in msg.beacons], msg.world, msg.agent, msg.realtime]
    elif isinstance(msg, CommandMsg):
        body = [SCHEMA_VERSION, T_COMMAND, msg.uav, msg.tick, msg.w, msg.target_x, msg.target_y, msg.known,
                _beacon_list(msg.beacon), msg.agent]
    elif isinstance(msg, StatusMsg):
        body = [SCHEMA_VERSION, T_STATUS, msg.state, msg.tick, msg.reason, msg.world]
    elif isinstance(msg, SupervisorRequest):
        body = [SCHEMA_VERSION, T_SUP, msg.req, msg.action, msg.uav, msg.event, msg.world]
    elif isinstance(msg, SupervisorReply):
        body = [SCHEMA_VERSION, T_SUP_REPLY, msg.req, msg.ok, msg.detail, msg.host, msg.supervisor]
    elif isinstance(msg, ReportMsg):
        body = [SCHEMA_VERSION, T_REPORT, msg.uav, msg.tick, msg.digest, msg.map, msg.agent, list(msg.ages),
                msg.age_sum]
    elif isinstance(msg, RadioMsg):
        body = [SCHEMA_VERSION, T_RADIO, msg.uav, msg.tick, [_beacon_list(b) for b in msg.beacons], msg.world]
    else:  # local misuse
        raise TypeError(f"not a message: {msg!r}")
    return msgpack.packb(body, use_bin_type=True)


def pack_beacon(b: Beacon) -> bytes:
    """One beacon as msgpack, for :func:`encode_radio`: a broadcast reaches many receivers
    and is packed once."""
    return msgpack.packb(_beacon_list(b), use_bin_type=True)


def _array_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x90 | n,))
    if n < 2**16:
        return b"\xdc" + n.to_bytes(2, "big")
    return b"\xdd" + n.to_bytes(4, "big")


def _spliced(head: list[Any], packed: list[bytes], tail: list[Any]) -> bytes:
    """``packb([*head, [beacon…], *tail])`` with the beacons already packed."""
    return b"".join((_array_header(len(head) + 1 + len(tail)), msgpack.packb(head, use_bin_type=True)[1:],
                     _array_header(len(packed)), *packed, msgpack.packb(tail, use_bin_type=True)[1:]))


def encode_radio(uav: int, tick: int, packed: list[bytes], world: str) -> bytes:
    """``encode(RadioMsg(uav, tick, beacons, world))``, byte for byte, from the beacons
    already packed by :func:`pack_beacon`."""
    return _spliced([SCHEMA_VERSION, T_RADIO, uav, tick], packed, [world])


def encode_tick(uav: int, tick: int, x: float, y: float, phi: float, packed: list[bytes], world: str, agent: str,
                realtime: bool) -> bytes:
    """``encode(TickMsg(uav, tick, x, y, phi, beacons, world, agent, realtime))``, byte for
    byte, from the beacons already packed by :func:`pack_beacon` (a beacon goes to each of
    its receivers' ticks)."""
    return _spliced([SCHEMA_VERSION, T_TICK, uav, tick, x, y, phi], packed, [world, agent, realtime])


# --- validation -------------------------------------------------------------------


def _bad(what: str, problem: str, value: Any = None) -> ProtocolError:
    shown = "" if value is None else f", got {value!r:.40}"
    return ProtocolError(f"{what}: {problem}{shown}", f"{what}: {problem}")


def _int(v: Any, what: str, lo: int = 0, hi: int = MAX_TICK) -> int:
    if type(v) is not int or not lo <= v <= hi:
        raise _bad(what, f"not an integer in [{lo}, {hi}]", v)
    return v


def _float(v: Any, what: str, bound: float = 1e9) -> float:
    if type(v) not in (int, float) or not math.isfinite(v) or abs(v) > bound:
        raise _bad(what, "not a finite number", v)
    return float(v)


def _bool(v: Any, what: str) -> bool:
    if type(v) is not bool:
        raise _bad(what, "not a boolean", v)
    return v


def _zid(v: Any, what: str) -> str:
    if not isinstance(v, str) or not valid_zid(v):
        raise _bad(what, "not a Zenoh id", v)
    return v


def _text(v: Any, what: str, limit: int) -> str:
    if not isinstance(v, str) or len(v) > limit:
        raise _bad(what, f"not a string of at most {limit} characters", v)
    return v


def _unpack(data: bytes, mtype: str, arity: int, max_bytes: int = MAX_PAYLOAD) -> list[Any]:
    if len(data) > max_bytes:
        raise ProtocolError(f"{mtype}: payload of {len(data)} bytes exceeds {max_bytes}", f"{mtype}: oversized")
    try:
        body = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True,
                               max_bin_len=MAX_DELTA, max_str_len=64 * 1024, max_array_len=MAX_BEACONS * 10,
                               max_map_len=1024, max_ext_len=0)
    except Exception as exc:  # msgpack raises many types (and RecursionError when nested deeply): all malformed
        raise ProtocolError(f"{mtype}: not msgpack ({type(exc).__name__})", f"{mtype}: not msgpack") from None
    if not isinstance(body, list) or len(body) < 2:
        raise ProtocolError(f"{mtype}: not an antiflock message", f"{mtype}: not an antiflock message")
    if body[0] != SCHEMA_VERSION:
        raise ProtocolError(f"{mtype}: schema version {body[0]!r:.20}, expected {SCHEMA_VERSION}",
                            f"{mtype}: wrong schema version")
    if body[1] != mtype:
        raise ProtocolError(f"message type {body[1]!r:.20}, expected {mtype!r}", f"{mtype}: wrong message type")
    if len(body) != arity:
        raise ProtocolError(f"{mtype}: {len(body)} fields, expected {arity}", f"{mtype}: wrong number of fields")
    return body


def _beacon(v: Any, what: str, max_uav: int = MAX_UAV) -> Beacon:
    if not isinstance(v, list) or len(v) != 12:
        raise _bad(what, "not a 12-field beacon")
    sender = _int(v[0], f"{what}.sender", 0, max_uav)
    resync = v[7]
    if not isinstance(resync, list) or len(resync) > min(max_uav + 1, MAX_UAV):
        raise _bad(f"{what}.resync", "not a list of UAV ids")
    if type(v[6]) is not bool:
        raise _bad(f"{what}.keyframe", "not a boolean")
    if not isinstance(v[8], bytes) or len(v[8]) > MAX_DELTA:
        raise _bad(f"{what}.delta", "not bytes")
    if not isinstance(v[11], bytes) or len(v[11]) > MAX_CUSTOM:
        raise _bad(f"{what}.payload", f"not bytes of at most {MAX_CUSTOM}")
    return Beacon(sender, _int(v[1], f"{what}.tick"), _float(v[2], f"{what}.x"), _float(v[3], f"{what}.y"),
                  _float(v[4], f"{what}.phi", 100.0), _int(v[5], f"{what}.seq", 1, MAX_TICK),
                  v[6], tuple(_int(r, f"{what}.resync", 0, max_uav) for r in resync), v[8],
                  _float(v[9], f"{what}.w", 100.0), _int(v[10], f"{what}.side", -1, 1), v[11])


def _key_uav(uav: int, key_uav: int | None, mtype: str) -> None:
    if key_uav is not None and uav != key_uav:
        raise ProtocolError(f"{mtype}: uav {uav} in a payload on the key of uav {key_uav} (spoofed sender)",
                            f"{mtype}: uav differs from its key")


def decode_tick(data: bytes, key_uav: int | None = None, max_uav: int = MAX_UAV) -> TickMsg:
    b = _unpack(data, T_TICK, 11)
    uav = _int(b[2], "tick.uav", 0, max_uav)
    _key_uav(uav, key_uav, T_TICK)
    if not isinstance(b[7], list) or len(b[7]) > MAX_BEACONS:
        raise _bad("tick.beacons", "not a list of beacons")
    beacons = tuple(_beacon(v, "tick.beacon", max_uav) for v in b[7])
    return TickMsg(uav, _int(b[3], "tick.tick"), _float(b[4], "tick.x"), _float(b[5], "tick.y"),
                   _float(b[6], "tick.phi", 100.0), beacons, _zid(b[8], "tick.world"), _zid(b[9], "tick.agent"),
                   _bool(b[10], "tick.realtime"))


def decode_command(data: bytes, key_uav: int | None = None, max_uav: int = MAX_UAV,
                   max_bytes: int = MAX_PAYLOAD, payload_cap: int = MAX_CUSTOM) -> CommandMsg:
    """An agent's answer; its beacon's custom payload is checked against the mission's
    ``payload_cap`` here, where it arrives, before the world relays it."""
    b = _unpack(data, T_COMMAND, 10, max_bytes)
    uav = _int(b[2], "cmd.uav", 0, max_uav)
    _key_uav(uav, key_uav, T_COMMAND)
    beacon = _beacon(b[8], "cmd.beacon", max_uav)
    if beacon.sender != uav:
        raise ProtocolError(f"cmd: beacon sender {beacon.sender} differs from uav {uav} (spoofed sender)",
                            "cmd: beacon sender differs from uav")
    try:
        decode_payload(beacon.payload, payload_cap)
    except ProtocolError as exc:
        raise ProtocolError(f"cmd: {exc}", f"cmd: {exc.reason}") from None
    return CommandMsg(uav, _int(b[3], "cmd.tick"), _float(b[4], "cmd.w", 100.0), _float(b[5], "cmd.target_x"),
                      _float(b[6], "cmd.target_y"), _int(b[7], "cmd.known", 0, 2**40), beacon,
                      _zid(b[9], "cmd.agent"))


def decode_status(data: bytes) -> StatusMsg:
    b = _unpack(data, T_STATUS, 6, 4096)
    if b[2] not in STATES:
        raise _bad("status.state", "unknown state", b[2])
    return StatusMsg(b[2], _int(b[3], "status.tick"), _text(b[4], "status.reason", 200), _zid(b[5], "status.world"))


def decode_report(data: bytes, key_uav: int | None = None, max_uav: int = MAX_UAV,
                  max_bytes: int = MAX_PAYLOAD) -> ReportMsg:
    b = _unpack(data, T_REPORT, 9, max_bytes)
    uav = _int(b[2], "report.uav", 0, max_uav)
    _key_uav(uav, key_uav, T_REPORT)
    if not isinstance(b[5], bytes):
        raise _bad("report.map", "not bytes")
    ages, age_sum = _age_histogram(b[7], b[8])
    return ReportMsg(uav, _int(b[3], "report.tick"), _text(b[4], "report.digest", 64), b[5],
                     _zid(b[6], "report.agent"), ages, age_sum)


MAX_AGE_COUNT = 2**53  # decisions × neighbours of one agent, far beyond any mission


def _age_histogram(counts: Any, total: Any) -> tuple[tuple[int, ...], int]:
    """A report's neighbour-age histogram: at most ``AGE_OVERFLOW + 1`` counts, each an
    integer in [0, 2**53], and the sum of the ages, an integer that is the histogram's
    (at least it, when the overflow bin holds ages only bounded below)."""
    if not isinstance(counts, list) or len(counts) > AGE_OVERFLOW + 1:
        raise _bad("report.ages", f"not a list of at most {AGE_OVERFLOW + 1} counts")
    hist = tuple(_int(c, "report.ages", 0, MAX_AGE_COUNT) for c in counts)
    s = _int(total, "report.age_sum", 0, MAX_AGE_COUNT * AGE_OVERFLOW * 4)
    low = sum(a * c for a, c in enumerate(hist))  # the overflow bin's ages are at least AGE_OVERFLOW
    over = hist[AGE_OVERFLOW] if len(hist) > AGE_OVERFLOW else 0
    if s < low or (not over and s != low):
        raise _bad("report.age_sum", "not the sum of its histogram's ages", s)
    return hist, s


def decode_radio(data: bytes, key_uav: int | None = None, max_uav: int = MAX_UAV, room: int = MAX_BEACONS,
                 max_tick: int = MAX_TICK) -> RadioMsg:
    """A realtime delivery; ``room``: how many more beacons the receiver can hold (checked
    before any beacon is), ``max_tick``: the mission's last tick."""
    b = _unpack(data, T_RADIO, 6)
    uav = _int(b[2], "radio.uav", 0, max_uav)
    _key_uav(uav, key_uav, T_RADIO)
    tick = _int(b[3], "radio.tick", 0, max_tick)
    # one instant delivers at most one beacon of each other UAV
    if not isinstance(b[4], list) or not 0 < len(b[4]) <= min(MAX_BEACONS, max_uav + 1):
        raise _bad("radio.beacons", "not a list of 1 beacon to one per UAV")
    if len(b[4]) > room:
        raise ProtocolError(f"radio: {len(b[4])} beacons, room for {room}",
                            "radio: more beacons than one tick can take")
    beacons = tuple(_beacon(v, "radio.beacon", max_uav) for v in b[4])
    return RadioMsg(uav, tick, beacons, _zid(b[5], "radio.world"))


def decode_supervisor_request(data: bytes, max_uav: int = MAX_UAV) -> SupervisorRequest:
    b = _unpack(data, T_SUP, 7, 4096)
    if b[3] not in SUPERVISOR_ACTIONS:
        raise _bad("sup.action", "unknown action", b[3])
    return SupervisorRequest(_int(b[2], "sup.req", 1), b[3], _int(b[4], "sup.uav", 0, max_uav),
                             _int(b[5], "sup.event", 0, 1_000_000), _zid(b[6], "sup.world"))


def decode_supervisor_reply(data: bytes) -> SupervisorReply:
    b = _unpack(data, T_SUP_REPLY, 7, 4096)
    if type(b[3]) is not bool:
        raise _bad("supr.ok", "not a boolean")
    host = _text(b[5], "supr.host", 32)
    if not valid_host(host):
        raise _bad("supr.host", "not a host name", host)
    return SupervisorReply(_int(b[2], "supr.req", 1), b[3], _text(b[4], "supr.detail", 500), host,
                           _zid(b[6], "supr.supervisor"))


# --- JSON ---------------------------------------------------------------------------


def _int64(text: str) -> int:
    """A JSON integer, refused beyond 64 bits (no field holds one; a float conversion of a
    huge one raises far from where it was read)."""
    if len(text.lstrip("-")) > 20 or not -2**63 <= (v := int(text)) < 2**64:
        raise ValueError(f"an integer beyond 64 bits ({len(text)} characters)")
    return v


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not a number")


def decode_json(data: bytes, what: str, max_bytes: int, *, nonfinite: bool = False) -> Any:
    """Parse a JSON payload of at most ``max_bytes``: strict UTF-8, no ``NaN``/``Infinity``,
    nesting that cannot exhaust the stack (the parser's RecursionError is a rejection).
    ``nonfinite``: read ``NaN``/``Infinity`` as floats, for a document whose every number is
    checked afterwards by a reader that names the field (a resolved scenario)."""
    if len(data) > max_bytes:
        raise ProtocolError(f"{what}: {len(data)} bytes exceed {max_bytes}", f"{what}: oversized")
    try:
        if nonfinite:
            return json.loads(data.decode("utf-8"), parse_int=_int64)
        return json.loads(data.decode("utf-8"), parse_constant=_no_constants, parse_int=_int64)
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise ProtocolError(f"{what}: not JSON ({type(exc).__name__}: {str(exc)[:60]})",
                            f"{what}: not JSON") from None


_TELEMETRY_COUNTS = ("beacons_heard", "beacons_rejected", "messages_rejected", "keyframes_sent", "keyframes_heard",
                     "resync_requests", "bytes_sent", "queue_dropped", "steps")


def decode_agent_telemetry(data: bytes, key_uav: int | None, max_uav: int = MAX_UAV) -> dict[str, Any]:
    """An agent's JSON telemetry (docs/protocol.md), checked field by field. Returns a
    fresh dict of exactly the known fields; anything unknown, missing, mistyped, out of
    range or non-finite is a :class:`ProtocolError`."""
    d = decode_json(data, "telemetry", MAX_TELEMETRY)
    if not isinstance(d, dict):
        raise _bad("telemetry", "not a JSON object")
    known_fields = {"uav", "zid", "tick", "neighbours", "known", "digest", "rejected_reasons", "integrity",
                    "step_ms_mean", *_TELEMETRY_COUNTS}
    extra = set(d) - known_fields
    if extra:
        raise _bad("telemetry", "unknown field", sorted(extra)[0])
    missing = known_fields - set(d)
    if missing:
        raise _bad("telemetry", "missing field", sorted(missing)[0])
    uav = _int(d["uav"], "telemetry.uav", 0, max_uav)
    _key_uav(uav, key_uav, "telemetry")
    out: dict[str, Any] = {"uav": uav, "zid": _zid(d["zid"], "telemetry.zid"),
                           "tick": _int(d["tick"], "telemetry.tick", -1)}
    nb = d["neighbours"]
    if not isinstance(nb, list) or len(nb) > min(max_uav + 1, 10_000):
        raise _bad("telemetry.neighbours", "not a list of UAV ids")
    out["neighbours"] = [_int(j, "telemetry.neighbours", 0, max_uav) for j in nb]
    known = _float(d["known"], "telemetry.known", 1.0)
    if known < 0:
        raise _bad("telemetry.known", "not a fraction in [0, 1]", known)
    out["known"] = known
    out["digest"] = _text(d["digest"], "telemetry.digest", 64)
    for name in _TELEMETRY_COUNTS:
        out[name] = _int(d[name], f"telemetry.{name}", 0, 2**53)
    step = _float(d["step_ms_mean"], "telemetry.step_ms_mean", 1e7)
    if step < 0:
        raise _bad("telemetry.step_ms_mean", "negative", step)
    out["step_ms_mean"] = step
    for name in ("rejected_reasons", "integrity"):
        table = d[name]
        if not isinstance(table, dict) or len(table) > MAX_REASONS:
            raise _bad(f"telemetry.{name}", f"not an object of at most {MAX_REASONS} counts")
        clean: dict[str, int] = {}
        for k, v in table.items():
            clean[_text(k, f"telemetry.{name}", 120)] = _int(v, f"telemetry.{name}", 0, 2**53)
        out[name] = clean
    return out
