"""The bus seam: a thin asyncio adapter around a Zenoh session.

Zenoh callbacks run on Zenoh's threads. Each does exactly one thing — hand the sample
to the event loop with ``loop.call_soon_threadsafe`` into a :class:`BoundedQueue` —
and never calls Zenoh or blocks. Queues are bounded with a stated overflow policy
and count what they drop. Sessions are closed explicitly (:meth:`ZenohBus.close`,
or ``async with``): callback subscribers keep a non-daemon thread that would hang
interpreter exit, and callbacks must be undeclared before the loop ends.

Configuration (:func:`zenoh_config`): multicast scouting off (peers are named
explicitly), shared-memory transport off (it can silently drop messages of a few KB
under CPU starvation, and keyframes are that size), and a short link lease on agents
so that a frozen process is noticed.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import os
import stat
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh

from .errors import BusError, ConfigError

__all__ = ["BoundedQueue", "BusError", "LivelinessChange", "Received", "ZenohBus", "open_session", "zenoh_config"]

log = logging.getLogger(__name__)
T = TypeVar("T")
LINK_SETTLE_S = 0.2  # how long a lost token is held back to tell a lost link from a lost owner (see watch_liveliness)


@dataclass(frozen=True, slots=True)
class Received:
    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class LivelinessChange:
    key: str
    alive: bool
    connected: bool = True  # a loss: whether this session still had its router once the loss had settled
    at: float = 0.0  # time.monotonic() when it was handed over


class BoundedQueue(Generic[T]):
    """An asyncio queue fed from other threads, bounded in items *and* in payload bytes.

    ``policy``: ``drop_newest`` refuses the new item when full; ``drop_oldest`` discards the
    oldest to make room. Items with a ``payload`` (``Received``) count their bytes against
    ``max_bytes``; what does not fit is dropped and counted (``dropped``), never queued."""

    def __init__(self, maxsize: int, policy: str = "drop_newest", max_bytes: int = 64 * 1024 * 1024) -> None:
        if policy not in ("drop_newest", "drop_oldest"):
            raise ValueError(policy)
        self.q: asyncio.Queue[T] = asyncio.Queue(maxsize)
        self.policy = policy
        self.max_bytes = max_bytes
        self.bytes = 0
        self.dropped = 0
        self.received = 0
        self.oversized = 0  # refused at the Zenoh callback: larger than the subscription allows

    @staticmethod
    def _size(item: object) -> int:
        payload = getattr(item, "payload", None)
        return len(payload) if isinstance(payload, bytes) else 0

    def offer(self, item: T) -> None:  # runs on the loop thread
        self.received += 1
        size = self._size(item)
        if size > self.max_bytes:
            self.dropped += 1
            return
        while self.q.full() or self.bytes + size > self.max_bytes:
            if self.policy == "drop_newest" or self.q.empty():
                self.dropped += 1
                return
            self.dropped += 1
            self.bytes -= self._size(self.q.get_nowait())
        self.bytes += size
        self.q.put_nowait(item)

    def refuse(self, _size: int) -> None:  # runs on the loop thread
        self.received += 1
        self.oversized += 1

    async def get(self) -> T:
        item = await self.q.get()
        self.bytes -= self._size(item)
        return item

    def get_nowait(self) -> T:
        item = self.q.get_nowait()
        self.bytes -= self._size(item)
        return item

    def empty(self) -> bool:
        return self.q.empty()

    def qsize(self) -> int:
        return self.q.qsize()

    def clear(self) -> None:
        while not self.q.empty():
            self.get_nowait()


MAX_CONFIG_FILE = 1024 * 1024  # a Zenoh configuration file given with --zenoh-config


def zenoh_config(*, mode: str = "client", connect: Iterable[str] = (), listen: Iterable[str] = (),
                 lease_ms: int | None = None, config_file: str | None = None,
                 overrides: Iterable[tuple[str, str]] = ()) -> zenoh.Config:
    """Layered as zenoh's own tools do: file → these flags → ``KEY:VALUE`` overrides. A file
    that cannot be read or parsed, or an override Zenoh refuses, is a :class:`ConfigError`
    naming it."""
    if config_file is not None:
        try:  # Zenoh reads it itself: a FIFO would hang it past any signal, /dev/zero grow without end
            st = os.stat(config_file)
        except OSError as exc:
            raise ConfigError("--zenoh-config", f"cannot use {config_file}: {exc.strerror}") from None
        if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_CONFIG_FILE:
            raise ConfigError("--zenoh-config", f"cannot use {config_file}: not a regular file of at most "
                                                f"{MAX_CONFIG_FILE} bytes")
        try:
            conf = zenoh.Config.from_file(config_file)
        except zenoh.ZError as exc:
            raise ConfigError("--zenoh-config", f"cannot use {config_file}: {_first_line(exc)}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    connect, listen = list(connect), list(listen)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    for key, value in overrides:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise ConfigError("--cfg", f"{key}:{value[:80]}: {_first_line(exc)}") from None
    return conf


def _first_line(exc: BaseException) -> str:
    return str(exc).split(" at ")[0].strip().splitlines()[0][:200] if str(exc) else type(exc).__name__


def open_session(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        where = config.get_json("connect/endpoints") or config.get_json("listen/endpoints")
        raise BusError(f"cannot open a Zenoh session ({where}): {_first_line(exc)}") from None


class TelemetryPublisher:
    """Telemetry nobody subscribes to is not even built: ``wanted`` follows Zenoh's matching
    status (a matching listener flips it from a Zenoh thread; reading a bool is safe)."""

    def __init__(self, bus: ZenohBus, pub: zenoh.Publisher) -> None:
        self.pub = pub
        status: Any = pub.matching_status  # a MatchingStatus (the type stubs say bool)
        self.wanted = bool(getattr(status, "matching", status))
        bus._declared.append(pub.declare_matching_listener(self._on_matching))

    def _on_matching(self, status: Any) -> None:
        self.wanted = bool(status.matching)

    def put(self, payload: bytes) -> None:
        self.pub.put(payload)


class ZenohBus:
    """One Zenoh session, owned by one asyncio loop."""

    def __init__(self, config: zenoh.Config) -> None:
        self.loop = asyncio.get_running_loop()
        self.session = open_session(config)
        self._declared: list[Any] = []
        self._closed = False

    async def __aenter__(self) -> ZenohBus:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def _hand_over(self, handle: Callable[[Any], None], item: Any) -> None:
        """From a Zenoh thread: run ``handle(item)`` on the loop (a queue's ``offer``)."""
        with contextlib.suppress(RuntimeError):  # the loop is closing; the item has nowhere to go
            self.loop.call_soon_threadsafe(handle, item)

    @property
    def zid(self) -> str:
        """This session's Zenoh id, as liveliness keys and messages carry it."""
        return str(self.session.info.zid())

    def subscribe(self, key: str, queue: BoundedQueue[Received], max_payload: int = 8 * 1024 * 1024) -> None:
        """Samples on ``key`` into ``queue``; a payload larger than ``max_payload`` is refused
        on the Zenoh thread, before it is copied (counted in ``queue.oversized``)."""

        def on_sample(sample: zenoh.Sample) -> None:
            n = len(sample.payload)
            if n > max_payload:
                self._hand_over(queue.refuse, n)
                return
            self._hand_over(queue.offer, Received(str(sample.key_expr), sample.payload.to_bytes()))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def watch_liveliness(self, key: str, queue: BoundedQueue[LivelinessChange], history: bool = True,
                         settle_s: float = LINK_SETTLE_S) -> None:
        """Token changes under ``key`` into ``queue``, in the order Zenoh reports them.

        A token that vanishes because this session lost its router is not its owner's doing.
        Zenoh reports those losses a fraction of a millisecond *before* the session's own
        list of routers empties, so a loss is held back ``settle_s`` and then marked with
        whether the session is still connected (``connected``); changes behind a held loss
        wait with it, so the order stays Zenoh's. Nothing is held while nothing was lost."""
        held: collections.deque[tuple[float, str, bool]] = collections.deque()
        cap = max(queue.q.maxsize, 1)

        def release() -> None:
            now = self.loop.time()
            while held and held[0][0] <= now:
                _, k, alive = held.popleft()
                queue.offer(LivelinessChange(k, alive, alive or self.connected(), time.monotonic()))
            if held:
                self.loop.call_at(held[0][0], release)

        def arrive(change: tuple[str, bool]) -> None:  # on the loop
            k, alive = change
            if alive and not held:
                queue.offer(LivelinessChange(k, True, True, time.monotonic()))
                return
            if len(held) >= cap:  # a flood of token changes: as a full queue would
                queue.received += 1
                queue.dropped += 1
                return
            held.append((self.loop.time() + settle_s, k, alive))
            if len(held) == 1:
                self.loop.call_at(held[0][0], release)

        def on_change(sample: zenoh.Sample) -> None:
            self._hand_over(arrive, (str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE))

        self._declared.append(self.session.liveliness().declare_subscriber(key, on_change, history=history))

    def serve(self, key: str, payload: bytes, encoding: str) -> None:
        """Answer every query on ``key`` with ``payload``. The query is handed to the loop
        like a sample and answered there (the callback itself never calls Zenoh)."""
        enc = zenoh.Encoding(encoding)

        def answer(query: zenoh.Query) -> None:
            with query:  # finalised on exit: the querier gets its answer now
                query.reply(key, payload, encoding=enc)

        self._declared.append(self.session.declare_queryable(key, lambda query: self._hand_over(answer, query)))

    def token(self, key: str) -> Any:
        tok = self.session.liveliness().declare_token(key)
        self._declared.append(tok)
        return tok

    def undeclare(self, declared: Any) -> None:
        with contextlib.suppress(ValueError):
            self._declared.remove(declared)
        with contextlib.suppress(Exception):
            declared.undeclare()

    def tokens(self, key: str, timeout_s: float = 2.0) -> list[str]:
        """The liveliness tokens present now under ``key`` (a blocking liveliness query: call
        it where a short wait is acceptable, e.g. at start-up)."""
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]

    def claim(self, own: str, pattern: str, timeout_s: float = 2.0) -> list[str]:
        """Declare this process's token ``own`` and return the *other* tokens matching
        ``pattern`` present now: another live process holding the same identity. Token
        first, then the query, so that of two processes starting at once each sees the
        other (both refuse; neither flies under a shared identity)."""
        self.token(own)
        return [k for k in self.tokens(pattern, timeout_s) if k != own]

    def publisher(self, key: str, encoding: str, *, block: bool = True, express: bool | None = None) -> zenoh.Publisher:
        """``block``: control traffic blocks rather than drops under congestion (lockstep
        must not lose a tick); telemetry drops. ``express`` (default off) sends at once
        instead of batching; measured no faster in lockstep (docs/benchmarks.md)."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding), congestion_control=cc,
                                             express=False if express is None else express)
        self._declared.append(pub)
        return pub

    def telemetry_publisher(self, key: str) -> TelemetryPublisher:
        """A JSON publisher that drops under congestion and knows whether anybody listens."""
        return TelemetryPublisher(self, self.publisher(key, "application/json", block=False))

    def connected(self) -> bool:
        """Whether the session has a router or peer right now (a client cut off from its
        router sees every remote liveliness token vanish)."""
        info = self.session.info
        return bool(info.routers_zid() or info.peers_zid())

    def put(self, key: str, payload: bytes, encoding: str) -> None:
        """A one-off message that must not be dropped under congestion (an agent's final
        report, sent when every agent of the run ends at once)."""
        self.session.put(key, payload, encoding=zenoh.Encoding(encoding),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # already gone with a dying session; closing anyway
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self.session.close()
