"""The message schema: round trips and strict rejection, including the safe policy's beacon
fields (the sender's command and committed escape circle)."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from antiflock_agents.beacon import Beacon
from antiflock_agents.errors import ProtocolError
from antiflock_agents.wire import (
    SCHEMA_VERSION,
    CommandMsg,
    RadioMsg,
    TickMsg,
    decode_command,
    decode_radio,
    decode_tick,
    encode,
)

finite = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def beacons(draw, sender=None):
    return Beacon(draw(st.integers(0, 50)) if sender is None else sender, draw(st.integers(0, 10**6)),
                  draw(finite), draw(finite), draw(st.floats(-3.2, 3.2)), draw(st.integers(1, 10**6)),
                  draw(st.booleans()), tuple(draw(st.lists(st.integers(0, 50), max_size=4))),
                  draw(st.binary(max_size=40)), draw(st.floats(-0.2, 0.2)), draw(st.sampled_from([-1, 0, 1])))


@settings(max_examples=60)
@given(st.data())
def test_round_trips(data):
    b = data.draw(beacons(sender=3))
    cmd = CommandMsg(3, b.tick, b.w, 10.0, 20.0, 7, b)
    assert decode_command(encode(cmd), 3) == cmd
    tick = TickMsg(2, 5, 1.0, 2.0, 0.5, tuple(data.draw(st.lists(beacons(), max_size=3))))
    assert decode_tick(encode(tick), 2) == tick
    assert decode_radio(encode(RadioMsg(4, b)), 4) == RadioMsg(4, b)


def _cmd_with_beacon(fields):
    return msgpack.packb([SCHEMA_VERSION, "cmd", 0, 5, 0.0, 0.0, 0.0, 0, fields], use_bin_type=True)


GOOD = [0, 5, 1.0, 2.0, 0.0, 1, True, [], b"\x01\x90", 0.1, 1]


@pytest.mark.parametrize("index, value, reason", [
    (10, 2, "beacon.side"),
    (10, -2, "beacon.side"),
    (10, 1.0, "beacon.side"),
    (9, float("nan"), "beacon.w"),
    (9, float("inf"), "beacon.w"),
    (9, "fast", "beacon.w"),
])
def test_bad_safety_fields_are_rejected_with_the_field_named(index, value, reason):
    fields = list(GOOD)
    fields[index] = value
    with pytest.raises(ProtocolError, match=reason.replace(".", r"\.")):
        decode_command(_cmd_with_beacon(fields), 0)


def test_a_version_1_beacon_is_rejected():
    assert decode_command(_cmd_with_beacon(GOOD), 0).beacon.side == 1
    with pytest.raises(ProtocolError, match="11-field beacon"):
        decode_command(_cmd_with_beacon(GOOD[:9]), 0)
    with pytest.raises(ProtocolError, match="schema version"):
        decode_command(msgpack.packb([1, "cmd", 0, 5, 0.0, 0.0, 0.0, 0, GOOD[:9]], use_bin_type=True), 0)
