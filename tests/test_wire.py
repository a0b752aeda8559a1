"""The message schema: round trips and strict rejection of everything else.

Every decoder of ``wire.py`` is fed (Hypothesis) arbitrary bytes, arbitrary msgpack values
(nested, huge, non-finite), and valid messages with one field replaced: it must return a
valid message or raise ``ProtocolError`` — never another exception — and the reasons it
gives must stay a small set without payload values in them (receivers count by reason)."""

from __future__ import annotations

import json
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from antiflock_agents.beacon import Beacon
from antiflock_agents.errors import ProtocolError
from antiflock_agents.wire import (
    MAX_TELEMETRY,
    SCHEMA_VERSION,
    CommandMsg,
    RadioMsg,
    ReportMsg,
    StatusMsg,
    SupervisorReply,
    SupervisorRequest,
    TickMsg,
    decode_agent_telemetry,
    decode_command,
    decode_json,
    decode_radio,
    decode_report,
    decode_status,
    decode_supervisor_reply,
    decode_supervisor_request,
    decode_tick,
    encode,
    encode_radio,
    encode_tick,
    pack_beacon,
)

finite = st.floats(-1e6, 1e6, allow_nan=False)
zids = st.text("0123456789abcdef", min_size=1, max_size=32)
ZID = "5c73d2e911ce15d488c94ce0d77a6e1d"


@st.composite
def beacons(draw, sender=None):
    return Beacon(draw(st.integers(0, 50)) if sender is None else sender, draw(st.integers(0, 10**6)),
                  draw(finite), draw(finite), draw(st.floats(-3.2, 3.2)), draw(st.integers(1, 10**6)),
                  draw(st.booleans()), tuple(draw(st.lists(st.integers(0, 50), max_size=4))),
                  draw(st.binary(max_size=40)), draw(st.floats(-0.2, 0.2)), draw(st.sampled_from([-1, 0, 1])))


@st.composite
def messages(draw):
    b = draw(beacons(sender=3))
    kind = draw(st.sampled_from(["tick", "cmd", "radio", "status", "report", "sup", "supr"]))
    if kind == "tick":
        return TickMsg(3, draw(st.integers(0, 10**6)), draw(finite), draw(finite), draw(st.floats(-3.2, 3.2)),
                       tuple(draw(st.lists(beacons(), max_size=3))), draw(zids), draw(zids), draw(st.booleans()))
    if kind == "cmd":
        return CommandMsg(3, b.tick, b.w, draw(finite), draw(finite), draw(st.integers(0, 10**6)), b, draw(zids))
    if kind == "radio":
        return RadioMsg(3, draw(st.integers(0, 10**6)), (b, *draw(st.lists(beacons(), max_size=3))), draw(zids))
    if kind == "status":
        return StatusMsg(draw(st.sampled_from(["ready", "ended"])), draw(st.integers(0, 10**6)),
                         draw(st.text(max_size=50)), draw(zids))
    if kind == "report":
        ages = tuple(draw(st.lists(st.integers(0, 10**9), max_size=12)))
        return ReportMsg(3, draw(st.integers(0, 10**6)), draw(st.text(max_size=20)), draw(st.binary(max_size=50)),
                         draw(zids), ages, sum(a * c for a, c in enumerate(ages)))
    if kind == "sup":
        return SupervisorRequest(draw(st.integers(1, 10**6)), draw(st.sampled_from(["kill", "freeze", "thaw",
                                                                                   "restart", "spawn"])),
                                 3, draw(st.integers(0, 1000)), draw(zids))
    return SupervisorReply(draw(st.integers(1, 10**6)), draw(st.booleans()), draw(st.text(max_size=50)),
                           draw(st.from_regex(r"[a-z0-9_.-]{1,32}", fullmatch=True)), draw(zids))


DECODERS = {
    "tick": lambda d: decode_tick(d, 3),
    "cmd": lambda d: decode_command(d, 3),
    "radio": lambda d: decode_radio(d, 3),
    "status": decode_status,
    "report": lambda d: decode_report(d, 3),
    "sup": decode_supervisor_request,
    "supr": decode_supervisor_reply,
    "telemetry": lambda d: decode_agent_telemetry(d, 3),
}
TYPE_OF = {TickMsg: "tick", CommandMsg: "cmd", RadioMsg: "radio", StatusMsg: "status", ReportMsg: "report",
           SupervisorRequest: "sup", SupervisorReply: "supr"}


@settings(max_examples=150)
@given(messages())
def test_every_message_round_trips(msg):
    assert DECODERS[TYPE_OF[type(msg)]](encode(msg)) == msg


@settings(max_examples=100)
@given(st.lists(beacons(), min_size=1, max_size=20), st.integers(0, 100_000), st.integers(0, 2**40), zids)
def test_a_radio_message_from_beacons_packed_once_is_the_one_encode_writes(bs, uav, tick, world):
    """The world packs a broadcast once and splices it into each receiver's message."""
    assert encode_radio(uav, tick, [pack_beacon(b) for b in bs], world) == encode(RadioMsg(uav, tick, tuple(bs), world))


@settings(max_examples=100)
@given(st.lists(beacons(), max_size=20), st.integers(0, 100_000), st.integers(0, 2**40), finite, finite,
       st.floats(-3.2, 3.2), zids, zids, st.booleans())
def test_a_tick_from_beacons_packed_once_is_the_one_encode_writes(bs, uav, tick, x, y, phi, world, agent, realtime):
    packed = [pack_beacon(b) for b in bs]
    assert encode_tick(uav, tick, x, y, phi, packed, world, agent, realtime) == encode(
        TickMsg(uav, tick, x, y, phi, tuple(bs), world, agent, realtime))


@pytest.mark.parametrize("n", [1, 15, 16, 17, 65535, 65536])
def test_a_radio_message_of_any_length_is_the_one_encode_writes(n):
    b = Beacon(1, 5, 1.0, 2.0, 0.5, 3, False, (), b"", 0.0, 0)
    assert encode_radio(3, 9, [pack_beacon(b)] * n, ZID) == encode(RadioMsg(3, 9, (b,) * n, ZID))
    assert encode_tick(3, 9, 1.0, 2.0, 0.0, [pack_beacon(b)] * n, ZID, ZID, True) == encode(
        TickMsg(3, 9, 1.0, 2.0, 0.0, (b,) * n, ZID, ZID, True))


def test_a_radio_message_holds_one_beacon_to_one_per_uav_for_a_tick_of_the_mission():
    b = Beacon(1, 5, 1.0, 2.0, 0.5, 3, False, (), b"", 0.0, 0)
    assert decode_radio(encode(RadioMsg(3, 7, (b, b), ZID)), 3).beacons == (b, b)
    assert len(decode_radio(encode(RadioMsg(3, 7, (b,) * 20, ZID)), 3, max_uav=19).beacons) == 20
    for bad, max_uav in (((), 19), ((b,) * 21, 19), ((b,) * 10_001, 100_000)):
        with pytest.raises(ProtocolError) as err:
            decode_radio(encode(RadioMsg(3, 7, bad, ZID)), 3, max_uav=max_uav)
        assert err.value.reason == "radio.beacons: not a list of 1 beacon to one per UAV"
    with pytest.raises(ProtocolError) as err:  # the receiver's room is checked before any beacon is
        decode_radio(encode(RadioMsg(3, 7, (b, b, b), ZID)), 3, room=2)
    assert err.value.reason == "radio: more beacons than one tick can take"
    with pytest.raises(ProtocolError) as err:
        decode_radio(encode(RadioMsg(3, 1501, (b,), ZID)), 3, max_tick=1500)
    assert err.value.reason == "radio.tick: not an integer in [0, 1500]"


def _outcome(decoder, data: bytes) -> str | None:
    """None if ``data`` decoded, else the rejection's reason; any other exception fails."""
    try:
        decoder(data)
    except ProtocolError as exc:
        assert len(exc.reason) <= 120
        return exc.reason
    return None


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=12) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=40)


@settings(max_examples=300)
@given(st.sampled_from(sorted(DECODERS)), st.binary(max_size=300))
def test_arbitrary_bytes_are_rejected_cleanly(name, data):
    _outcome(DECODERS[name], data)


@settings(max_examples=300)
@given(st.sampled_from(sorted(DECODERS)), st.lists(msgpack_values, max_size=12))
def test_arbitrary_msgpack_is_rejected_cleanly(name, body):
    for head in ([], [SCHEMA_VERSION, name]):
        _outcome(DECODERS[name], msgpack.packb(head + body, use_bin_type=True))


@settings(max_examples=300)
@given(messages(), st.data())
def test_a_valid_message_with_one_field_replaced_is_taken_only_if_still_valid(msg, data):
    body = msgpack.unpackb(encode(msg), raw=False)
    i = data.draw(st.integers(0, len(body) - 1))
    body[i] = data.draw(msgpack_values)
    reason = _outcome(DECODERS[TYPE_OF[type(msg)]], msgpack.packb(body, use_bin_type=True))
    if reason is not None:
        assert repr(body[i])[:12] not in reason or isinstance(body[i], (bool, type(None)))  # no values in reasons


def test_reasons_stay_a_small_set_whatever_the_junk():
    import random

    rng = random.Random(7)
    reasons = set()
    for _ in range(3000):
        name = rng.choice(sorted(DECODERS))
        body = [SCHEMA_VERSION, name] + [rng.choice([rng.random(), rng.randint(-2**60, 2**60), "x" * rng.randint(0, 9),
                                                     b"\x00" * rng.randint(0, 9), None, [], {}, math.nan])
                                         for _ in range(rng.randint(0, 12))]
        reason = _outcome(DECODERS[name], msgpack.packb(body, use_bin_type=True))
        if reason:
            reasons.add(reason)
    assert 10 < len(reasons) < 120


def _cmd_with_beacon(fields):
    return msgpack.packb([SCHEMA_VERSION, "cmd", 0, 5, 0.0, 0.0, 0.0, 0, fields, ZID], use_bin_type=True)


GOOD = [0, 5, 1.0, 2.0, 0.0, 1, True, [], b"\x01\x90", 0.1, 1, b""]


@pytest.mark.parametrize("index, value, reason", [
    (10, 2, "cmd.beacon.side"),
    (10, -2, "cmd.beacon.side"),
    (10, 1.0, "cmd.beacon.side"),
    (9, float("nan"), "cmd.beacon.w"),
    (9, float("inf"), "cmd.beacon.w"),
    (9, "fast", "cmd.beacon.w"),
    (1, 2**53, "cmd.beacon.tick"),
    (0, 1, "cmd: beacon sender differs from uav"),
])
def test_bad_fields_are_rejected_with_the_field_named(index, value, reason):
    fields = list(GOOD)
    fields[index] = value
    with pytest.raises(ProtocolError) as err:
        decode_command(_cmd_with_beacon(fields), 0)
    assert err.value.reason.startswith(reason)


def test_older_schemas_and_foreign_ids_are_rejected():
    assert decode_command(_cmd_with_beacon(GOOD), 0).beacon.side == 1
    with pytest.raises(ProtocolError, match="12-field beacon"):
        decode_command(_cmd_with_beacon(GOOD[:9]), 0)
    with pytest.raises(ProtocolError, match="schema version"):  # a schema-2 command: no process id
        decode_command(msgpack.packb([2, "cmd", 0, 5, 0.0, 0.0, 0.0, 0, GOOD], use_bin_type=True), 0)
    for bad in ("", "XYZ", "0" * 33, 7):
        with pytest.raises(ProtocolError, match="Zenoh id"):
            decode_command(msgpack.packb([SCHEMA_VERSION, "cmd", 0, 5, 0.0, 0.0, 0.0, 0, GOOD, bad]), 0)
    with pytest.raises(ProtocolError, match="spoofed"):
        decode_command(_cmd_with_beacon(GOOD), 1)


# --- JSON -------------------------------------------------------------------------------

TELEMETRY = {"uav": 3, "zid": ZID, "tick": 10, "neighbours": [1, 2], "known": 0.25, "digest": "ab12",
             "beacons_heard": 4, "beacons_rejected": 0, "messages_rejected": 0, "rejected_reasons": {},
             "integrity": {}, "keyframes_sent": 1, "keyframes_heard": 1, "resync_requests": 0, "bytes_sent": 10,
             "queue_dropped": 0, "steps": 11, "step_ms_mean": 0.2}


def test_agent_telemetry_is_taken_field_by_field():
    assert decode_agent_telemetry(json.dumps(TELEMETRY).encode(), 3) == TELEMETRY
    for change, reason in [({"uav": 4}, "uav differs from its key"), ({"known": 1.5}, "telemetry.known"),
                           ({"extra": 1}, "unknown field"), ({"neighbours": [-1]}, "telemetry.neighbours"),
                           ({"steps": 2**60}, "telemetry.steps"), ({"zid": "nope"}, "telemetry.zid"),
                           ({"rejected_reasons": {f"r{i}": 1 for i in range(65)}}, "telemetry.rejected_reasons")]:
        with pytest.raises(ProtocolError) as err:
            decode_agent_telemetry(json.dumps(TELEMETRY | change).encode(), 3)
        assert reason in err.value.reason
    missing = dict(TELEMETRY)
    del missing["known"]
    with pytest.raises(ProtocolError, match="missing field"):
        decode_agent_telemetry(json.dumps(missing).encode(), 3)


@pytest.mark.parametrize("payload", [
    b"[" * 100_000 + b"]" * 100_000,  # nested deeper than any stack
    b'{"a":' * 5000 + b"1" + b"}" * 5000,
    b'{"uav": 3, "known": NaN}',
    b'{"uav": 3, "known": Infinity}',
    b"\xff\xfe not utf-8",
    b" " * (MAX_TELEMETRY + 1),
])
def test_hostile_json_is_rejected_not_raised(payload):
    with pytest.raises(ProtocolError):
        decode_agent_telemetry(payload, 3)
    with pytest.raises(ProtocolError):
        decode_json(payload, "x", 64 * 1024)


@settings(max_examples=200)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner,
                                                                                  max_size=5), max_leaves=30))
def test_any_json_value_is_taken_or_rejected_cleanly(value):
    _outcome(DECODERS["telemetry"], json.dumps(value).encode())
