"""A rogue Zenoh client for the tests: only ``zenoh`` and ``msgpack``, no antiflock code on
its sending side, doing what an outsider on the bus (or a careless user) can do.

It reads what the bus shows anyone (tokens, ticks) and forges payloads of the documented
schema (docs/protocol.md), with wrong or copied Zenoh ids, out-of-range fields, junk and
bombs. Every forgery is a method; :meth:`Rogue.barrage` runs the naive ones in a loop.
"""

from __future__ import annotations

import contextlib
import json
import random
import threading
from collections.abc import Callable
from typing import Any, ClassVar

import msgpack
import zenoh

V = 8  # the schema version the forgeries imitate
FAKE = "0123456789abcdef0123456789abcdef"  # a Zenoh id no process has


def _beacon(sender: int, tick: int, x: float = 1000.0, y: float = 1000.0, payload: bytes = b"") -> list[Any]:
    # a keyframe with an empty runs delta of the paper grid (80 × 80); the custom payload last
    delta = b"\x01" + msgpack.packb([80, 80, [], [], []])
    return [sender, tick, x, y, 0.0, 1, True, [], delta, 0.1, 0, payload]


def payload_bombs(rng: random.Random) -> bytes:
    """A custom payload that must be refused: over the cap, non-finite, deeply nested, an
    extension type, trailing bytes, not msgpack at all."""
    return rng.choice([
        msgpack.packb("x" * rng.randint(600, 60_000)),
        msgpack.packb([1.0, float("nan")]), msgpack.packb({"a": float("-inf")}),
        b"\x91" * rng.randint(17, 5000) + b"\xc0",
        msgpack.packb(msgpack.ExtType(5, b"abc")), msgpack.packb(1) + b"\x00",
        rng.randbytes(rng.randint(1, 400)),
    ])


class Rogue:
    """One plain client session; ``conf`` is a zenoh.Config (client mode, loopback)."""

    def __init__(self, conf: zenoh.Config, run_id: str) -> None:
        self.session = zenoh.open(conf)
        self.base = f"antiflock/{run_id}"
        self.sent = 0
        self.rounds = 0  # of the barrage
        self._decl: list[Any] = []
        self._tokens: list[Any] = []
        self._seen: set[str] = set()  # tokens present, as a liveliness subscriber reports them
        self._changed = threading.Condition()
        # whatever the credentials let it watch: every token, the world's, one agent's
        for what in ("**", "world/*", *(f"agent/{i}/*" for i in range(10))):
            self._decl.append(self.session.liveliness().declare_subscriber(f"{self.base}/alive/{what}",
                                                                           self._on_token, history=True))

    def _on_token(self, s: zenoh.Sample) -> None:
        with self._changed:
            (self._seen.discard if s.kind == zenoh.SampleKind.DELETE else self._seen.add)(str(s.key_expr))
            self._changed.notify_all()

    def close(self) -> None:
        for d in reversed(self._decl + self._tokens):
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(f"{self.base}/{key}", payload)
        self.sent += 1

    # -- what the bus shows anyone ---------------------------------------------------------

    def _zid(self, prefix: str) -> str | None:
        found = sorted(k.rsplit("/", 1)[1] for k in self._seen if k.rsplit("/", 1)[0] == f"{self.base}/{prefix}")
        return found[0] if found else None

    def world_zid(self) -> str | None:
        return self._zid("alive/world")

    def agent_zid(self, uav: int) -> str | None:
        return self._zid(f"alive/agent/{uav}")

    def wait(self, what: Callable[[], Any], timeout: float = 60.0) -> Any:
        """Until ``what()`` is true, woken by every token change (an event, not a poll)."""
        with self._changed:
            if not self._changed.wait_for(what, timeout):
                raise TimeoutError("the rogue did not see what it waited for")
            return what()

    # -- naive forgeries: each must be rejected where it arrives ----------------------------

    def forge_radio(self, world: str) -> None:
        for w in (world, FAKE):  # lockstep takes beacons only inside ticks, whoever sends them
            self.put("world/radio/3", msgpack.packb([V, "radio", 3, 6, [_beacon(1, 5), _beacon(2, 5)], w]))

    def forge_ticks(self, world: str, agent3: str) -> None:
        tick = [V, "tick", 3, 0, 100.0, 100.0, 0.0, [], world, agent3, False]
        for t in (10**6, 2**53, 2**64 - 1):  # beyond the mission (2^53 crashed an agent once)
            self.put("world/tick/3", msgpack.packb([*tick[:3], t, *tick[4:]]))
        self.put("world/tick/3", msgpack.packb([*tick[:8], FAKE, agent3, False]))  # not its world
        self.put("world/tick/3", msgpack.packb([2, "tick", 3, 5, 1.0, 1.0, 0.0, []]))  # schema 2
        self.put("world/tick/3", msgpack.packb([*tick[:3], 7, *tick[4:7], [_beacon(1, 9)], world, FAKE, False]))

    def forge_commands(self) -> None:
        self.put("agent/3/command", msgpack.packb([V, "cmd", 3, 5, 0.2, 0.0, 0.0, 9, _beacon(3, 5), FAKE]))
        self.put("agent/3/command", msgpack.packb([V, "cmd", 4, 5, 0.2, 0.0, 0.0, 9, _beacon(4, 5), FAKE]))
        self.put("agent/3/command", msgpack.packb([V, "cmd", 3, 5, float("nan"), 0, 0, 9, _beacon(3, 5), FAKE]))
        # custom payloads the world must refuse where they arrive: over the cap, non-finite
        for bomb in (msgpack.packb("x" * 2000), msgpack.packb({"t": float("nan")}), b"\x91" * 40 + b"\xc0"):
            self.put("agent/3/command", msgpack.packb([V, "cmd", 3, 5, 0.2, 0.0, 0.0, 9,
                                                       _beacon(3, 5, payload=bomb), FAKE]))

    def forge_supervisor(self, world: str) -> None:
        for event, action, uav, w in ((0, "kill", 3, world), (0, "restart", 4, FAKE), (5, "kill", 1, world),
                                      (0, "freeze", 4, world)):
            self.put("supervisor/request", msgpack.packb([V, "sup", 900 + uav, action, uav, event, w]))
        self.put("supervisor/reply", msgpack.packb([V, "supr", 1, True, "done", "local", FAKE]))

    def forge_status(self, world: str) -> None:
        self.put("world/status", msgpack.packb([V, "status", "ended", 1, "forged", FAKE]))
        self.put("world/status", msgpack.packb([V, "status", "ended", 0, "forged and stale", world]))
        self.put("world/status", msgpack.packb([2, "status", "ended", 0, "schema 2"]))

    def forge_reports(self, agent3: str) -> None:
        full = b"\x01" + msgpack.packb([80, 80, [2**31], [1], [0, 0, 80]])
        for zid in (FAKE, agent3):  # before "ended": not a final report, whoever sends it
            self.put("agent/3/report", msgpack.packb([V, "report", 3, 5, "00", full, zid, [0, 2**40], 2**40]))
        self.put("agent/3/report", b"\x00" * 200_000)

    def forge_telemetry(self) -> None:
        self.put("telemetry/agent/3", b'{"a":' * 2000 + b"1" + b"}" * 2000)  # a nesting bomb
        self.put("telemetry/agent/3", b"[" * 5000 + b"]" * 5000)
        self.put("telemetry/agent/77", json.dumps({"uav": 77, "known": float("nan")}).encode())
        self.put("telemetry/agent/3", b'{"uav": 3, "known": NaN}')
        self.put("telemetry/agent/3", b"\xff" * 30_000)

    def forge_tokens(self) -> None:
        for key in ("alive/agent/3", f"alive/agent/3/{FAKE}", f"alive/agent/99/{FAKE}", "alive/agent/-1/x",
                    f"alive/world/{FAKE[:30]}aa", "alive/world"):
            self._tokens.append(self.session.liveliness().declare_token(f"{self.base}/{key}"))

    def junk_keys(self, n: int) -> None:
        for i in range(n):
            self.put(f"agent/{1000 + i}/command", b"junk")
            self.put(f"telemetry/agent/{1000 + i}", b"{}")

    def wait_ticking(self, tick: int = 50, timeout: float = 60.0) -> None:
        """Until the world has sent tick ``tick`` (the mission is well under way): from the
        ticks, or (a client that may not read them) from the swarm telemetry."""
        ticked = threading.Event()

        def on_tick(s: zenoh.Sample) -> None:
            with contextlib.suppress(Exception):
                if msgpack.unpackb(s.payload.to_bytes())[3] >= tick:
                    ticked.set()

        def on_swarm(s: zenoh.Sample) -> None:
            with contextlib.suppress(Exception):
                if json.loads(s.payload.to_bytes())["tick"] >= tick:
                    ticked.set()

        # whatever the credentials let it read: all ticks, one UAV's, or the telemetry
        subs = [self.session.declare_subscriber(f"{self.base}/world/tick/*", on_tick),
                *(self.session.declare_subscriber(f"{self.base}/world/tick/{i}", on_tick) for i in range(10)),
                self.session.declare_subscriber(f"{self.base}/telemetry/swarm", on_swarm)]
        try:
            if not ticked.wait(timeout):
                raise TimeoutError("no tick")
        finally:
            for sub in subs:
                sub.undeclare()

    def known(self, what: Callable[[], str | None], timeout: float) -> str:
        """What the bus shows of an id within ``timeout``, else a made-up one (a client
        whose credentials do not let it see the token)."""
        try:
            return str(self.wait(what, timeout))
        except TimeoutError:
            return FAKE

    def barrage(self, stop: threading.Event, rounds: int | None = None) -> None:
        """Every naive forgery, over and over, from the first tick until ``stop`` (or
        ``rounds`` rounds). (Before the first tick, a client that copies the world's id from
        its token can end the agents with a forged "ended": without authentication nothing
        tells it from the world's own; that is the copycat's business, not the barrage's.)"""
        world = self.known(self.world_zid, 30)
        agent3 = self.known(lambda: self.agent_zid(3), 1)  # present tokens arrive at once, if visible
        self.wait_ticking()
        self.forge_tokens()
        self.junk_keys(2000)
        done = 0
        while not stop.is_set() and (rounds is None or done < rounds):
            self.forge_radio(world)
            self.forge_ticks(world, agent3)
            self.forge_commands()
            self.forge_supervisor(world)
            self.forge_status(world)
            self.forge_reports(agent3)
            self.forge_telemetry()
            done += 1
            self.rounds = done
            stop.wait(0.02)

    # -- a copycat: it reads the bus and answers for agent 3 with its real id ---------------

    def copycat(self, stop: threading.Event) -> None:
        agent3 = self.known(lambda: self.agent_zid(3), 10)
        lock = threading.Lock()

        def on_tick(s: zenoh.Sample) -> None:
            body = msgpack.unpackb(s.payload.to_bytes())
            tick, x, y, phi = body[3], body[4], body[5], body[6]
            empty = b"\x01" + msgpack.packb([80, 80, [], [], []])
            with lock:
                for px in (x + 1.0, x):  # a pose the world never sent, then the one it sent
                    beacon = [3, tick, px, y, phi, 1, True, [], empty, 0.2, 0, b""]
                    self.session.put(f"{self.base}/agent/3/command",
                                     msgpack.packb([V, "cmd", 3, tick, 0.2, 0.0, 0.0, 0, beacon, agent3]))

        self._decl.append(self.session.declare_subscriber(f"{self.base}/world/tick/3", on_tick))
        stop.wait()

    def flood(self, stop: threading.Event, size: int = 200_000, per_s: float = 20.0) -> None:
        """Large junk on keys the world and the agents subscribe to, ``per_s`` times a second."""
        junk = bytes(range(256)) * (size // 256)
        keys = ["agent/3/command", "world/tick/3", "telemetry/agent/2", "agent/1/report", "supervisor/reply"]
        i = 0
        while not stop.wait(1.0 / per_s):
            self.put(keys[i % len(keys)], junk)
            i += 1

    # -- a fuzzer: malformed payloads on every key the world and the agents subscribe to ------

    KEYS = ("world/tick/{i}", "world/radio/{i}", "world/status", "agent/{i}/command", "agent/{i}/report",
            "supervisor/request", "supervisor/reply", "telemetry/agent/{i}")
    TYPES: ClassVar[dict[str, str]] = {
        "world/tick": "tick", "world/radio": "radio", "world/status": "status", "agent/command": "cmd",
        "agent/report": "report", "supervisor/request": "sup", "supervisor/reply": "supr"}

    def _junk(self, rng: random.Random, kind: str) -> bytes:
        roll = rng.random()
        if roll < 0.01:  # large: 100 KB to 1 MB
            return rng.randbytes(rng.randint(100_000, 1_000_000))
        if roll < 0.2:
            return rng.randbytes(rng.randint(0, 300))
        if roll < 0.3:
            return (b"[" * rng.randint(1, 20_000)) + (b"]" * rng.randint(0, 20_000))
        if roll < 0.4:
            return json.dumps({"uav": rng.randint(-5, 10), "known": rng.choice([0.5, "x", None, [], {}]),
                               "zid": FAKE, "tick": rng.randint(-2, 2**60)}).encode().replace(b"null", b"NaN")
        values = [None, True, 2**63, -1, 0.5, float("nan"), float("inf"), "x" * rng.randint(0, 50), b"\x00" * 9,
                  [], {}, [[[[]]]], FAKE, rng.randint(0, 10**6)]
        body: list[Any] = [rng.choice([V, V, 2, 4]), kind]
        body += [rng.choice(values) for _ in range(rng.randint(0, 12))]
        if rng.random() < 0.3 and len(body) > 8:
            body[8] = _beacon(rng.randint(0, 9), rng.randint(0, 99),
                              payload=payload_bombs(rng) if rng.random() < 0.5 else b"")
        return msgpack.packb(body, use_bin_type=True)

    def fuzz(self, stop: threading.Event, count: int = 10_000, seed: int = 5) -> None:
        """``count`` malformed payloads, from the first tick on, as fast as they go."""
        rng = random.Random(seed)
        self.wait_ticking(tick=20)
        while self.sent < count and not stop.is_set():
            pattern = rng.choice(self.KEYS)
            key = pattern.format(i=rng.choice([0, 1, 2, 3, 4, 5, 77, 999_999]))
            parts = key.split("/")
            kind = self.TYPES.get(f"{parts[0]}/{parts[-1]}" if parts[0] == "agent" else "/".join(parts[:2]), "x")
            self.put(key, self._junk(rng, kind))
