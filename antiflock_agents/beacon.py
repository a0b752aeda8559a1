"""The radio beacon: what a UAV broadcasts each tick (pose, command and committed escape
circle, map delta, sync state, the policy's custom payload).

This is the in-memory form shared by the agent core, the single-process engine and
the wire schema (which adds the msgpack codec and validation on top).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Beacon"]


@dataclass(frozen=True, slots=True)
class Beacon:
    sender: int
    tick: int  # the tick at which it was sent
    x: float
    y: float
    phi: float
    seq: int  # 1, 2, 3, … per sender process; a restarted agent starts again at 1
    keyframe: bool  # ``delta`` is the sender's full map at ``seq``
    resync: tuple[int, ...]  # peers from which the sender wants a keyframe
    delta: bytes  # encoded coverage-map delta (``coverage.encode_delta``)
    w: float = 0.0  # the turn rate the sender answered with at ``tick``
    side: int = 0  # the sender's committed escape circle (+1 left, −1 right, 0 none)
    payload: bytes = b""  # the policy's custom payload, msgpack (``wire.encode_payload``); b"": none
