"""The radio medium: range filter, latency, loss, bandwidth, per-link counters.

Pure and seeded (a ``numpy.random.Generator`` passed in): the world calls
``send`` for every broadcast of tick k and ``deliver(k)`` for what arrives at tick k.

- Range: receivers strictly within ``Rc`` of the sender *at send time*, live, not the
  sender, and not separated from it by a partition.
- Latency: ``latency_ticks`` (≥ 1), or a distribution in milliseconds — ``constant``,
  ``uniform`` (``latency_ms`` to ``latency_ms_max``) or ``exponential`` (mean
  ``latency_ms``) — rounded up to whole ticks, never below one tick.
- Loss: Bernoulli ``loss`` per reception, plus ``loss_edge·(d/Rc)²``, a distance-dependent
  rate that rises towards the edge of the range.
- Bandwidth: ``bandwidth_bps`` per sender; a beacon waits for the sender's earlier ones
  (queueing adds delay); one that would wait longer than ``queue_s`` is dropped.
Random draws happen in (sender, receiver) order, so a run is a function of its seed.

Latency statistics are kept as a histogram at 10 µs resolution (:class:`LatencyHistogram`),
not as one number per delivery: memory and the cost of a summary stay flat however long
and large the run (50 UAVs for an hour would otherwise hold tens of millions of floats).
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from antiflock_agents.mission import RadioConfig

__all__ = ["LatencyHistogram", "LinkStats", "RadioConfig", "RadioMedium"]

M = TypeVar("M")


@dataclass(slots=True)
class LinkStats:
    messages: int = 0
    bytes: int = 0
    drops: int = 0
    latency_ms_sum: float = 0.0


class LatencyHistogram:
    """Counts of latencies rounded to ``RESOLUTION_MS``; percentiles interpolate between
    order statistics exactly as ``numpy.percentile`` (method "linear") does on the rounded
    samples. Lockstep latencies are whole ticks, so there they are exact."""

    RESOLUTION_MS = 0.01

    __slots__ = ("counts", "n")

    def __init__(self) -> None:
        self.counts: Counter[int] = Counter()  # in units of RESOLUTION_MS
        self.n = 0

    def add(self, ms: float) -> None:
        self.counts[round(ms / self.RESOLUTION_MS)] += 1
        self.n += 1

    def samples(self) -> list[float]:
        """Every recorded latency (rounded), in increasing order — for tests and small runs."""
        return [v * self.RESOLUTION_MS for v in sorted(self.counts) for _ in range(self.counts[v])]

    def percentile(self, q: float) -> float:
        if self.n == 0:
            return 0.0
        pos = q / 100.0 * (self.n - 1)
        lo, hi = math.floor(pos), math.ceil(pos)
        v_lo = v_hi = None
        seen = 0
        for v in sorted(self.counts):
            seen += self.counts[v]
            if v_lo is None and seen > lo:
                v_lo = v
            if seen > hi:
                v_hi = v
                break
        assert v_lo is not None and v_hi is not None
        return (v_lo + (v_hi - v_lo) * (pos - lo)) * self.RESOLUTION_MS


@dataclass(slots=True)
class RadioMedium(Generic[M]):
    config: RadioConfig
    Rc: float
    T: float
    rng: np.random.Generator
    partition: dict[int, int] = field(default_factory=dict)  # uav → group; absent: group 0
    links: dict[tuple[int, int], LinkStats] = field(default_factory=lambda: defaultdict(LinkStats))
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    bytes_sent: int = 0
    realtime: bool = False  # True: nothing is queued; the caller delivers by timers
    _queue: dict[int, list[tuple[int, int, M]]] = field(default_factory=lambda: defaultdict(list))
    _busy_until: dict[int, float] = field(default_factory=dict)

    def _latency_s(self) -> float:
        c = self.config
        if c.latency == "ticks":
            return c.latency_ticks * self.T
        if c.latency == "constant":
            ms = c.latency_ms
        elif c.latency == "uniform":
            ms = float(self.rng.uniform(c.latency_ms, c.latency_ms_max))
        else:
            ms = float(self.rng.exponential(c.latency_ms)) if c.latency_ms > 0 else 0.0
        return ms / 1000.0

    def send(self, tick: int, sender: int, message: M, size: int, x: np.ndarray, y: np.ndarray,
             alive: np.ndarray) -> list[tuple[int, float, int, bool]]:
        """Route one broadcast sent at ``tick`` (positions are those at send time).

        Each surviving reception is queued for ``deliver`` at its arrival tick (at least
        k + 1). A realtime radio queues nothing and returns, per reception, ``(receiver,
        delay in seconds, arrival tick, exact)`` for a world that delivers by timers: the
        arrival tick is the first tick starting at or after the arrival (as ``deliver``
        would give it), ``exact`` says the arrival is that tick's start."""
        c = self.config
        rc = c.range_m if c.range_m is not None else self.Rc
        self.sent += 1
        self.bytes_sent += size
        now = tick * self.T
        depart = now
        if c.bandwidth_bps is not None:
            start = max(now, self._busy_until.get(sender, now))
            if start - now > c.queue_s:
                # queue overflow: the broadcast never leaves; count it on every would-be link
                self._count_drops(sender, x, y, alive, rc)
                return []
            depart = start + size * 8.0 / c.bandwidth_bps
            self._busy_until[sender] = depart
        dx = x - x[sender]
        dy = y - y[sender]
        d = np.hypot(dx, dy)
        group = self.partition.get(sender, 0)
        routed: list[tuple[int, float, int, bool]] = []
        for j in np.flatnonzero(alive & (d < rc)).tolist():
            if j == sender or self.partition.get(j, 0) != group:
                continue
            link = self.links[(sender, j)]
            p_loss = c.loss + c.loss_edge * (float(d[j]) / rc) ** 2
            if p_loss > 0 and self.rng.random() < p_loss:
                link.drops += 1
                self.dropped += 1
                continue
            arrive = depart + self._latency_s()
            arrive_ticks = arrive / self.T
            at = max(tick + 1, math.ceil(arrive_ticks - 1e-9))
            lat_ms = (at - tick) * self.T * 1000.0
            link.messages += 1
            link.bytes += size
            link.latency_ms_sum += lat_ms
            self.delivered += 1
            if self.realtime:
                delay = max(arrive - now, 0.0)
                self.latency.add(delay * 1000.0)
                routed.append((j, delay, at, abs(arrive_ticks - at) <= 1e-9))
            else:
                self.latency.add(lat_ms)
                self._queue[at].append((j, sender, message))
        return routed

    def _count_drops(self, sender: int, x: np.ndarray, y: np.ndarray, alive: np.ndarray, rc: float) -> None:
        d = np.hypot(x - x[sender], y - y[sender])
        for j in np.flatnonzero(alive & (d < rc)).tolist():
            if j != sender:
                self.links[(sender, j)].drops += 1
                self.dropped += 1

    def deliver(self, tick: int) -> dict[int, list[M]]:
        """Everything arriving at ``tick``, per receiver, in (sender, send order) order."""
        out: dict[int, list[M]] = defaultdict(list)
        for j, _sender, m in sorted(self._queue.pop(tick, ()), key=lambda e: (e[0], e[1])):
            out[j].append(m)
        return out

    def forget(self, receivers: Iterable[int]) -> None:
        """Drop queued deliveries to UAVs that are gone."""
        gone = set(receivers)
        for k in list(self._queue):
            self._queue[k] = [e for e in self._queue[k] if e[0] not in gone]

    def stats(self, uavs: int, sim_s: float) -> dict[str, Any]:
        return {
            "messages_sent": self.sent,
            "messages_delivered": self.delivered,
            "messages_dropped": self.dropped,
            "bytes_per_uav_s": round(self.bytes_sent / max(uavs, 1) / max(sim_s, self.T), 3),
            "latency_ms_p50": round(self.latency.percentile(50), 3),
            "latency_ms_p99": round(self.latency.percentile(99), 3),
        }

    def link_table(self) -> list[dict[str, Any]]:
        return [{"from": a, "to": b, "messages": s.messages, "bytes": s.bytes, "drops": s.drops,
                 "latency_ms_mean": round(s.latency_ms_sum / s.messages, 3) if s.messages else None}
                for (a, b), s in sorted(self.links.items())]
