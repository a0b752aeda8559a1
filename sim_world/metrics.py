"""Ground-truth metrics, computed by the world from true poses (never from agents).

Per tick: cumulative coverage AC(t) (cells ever within Rs of a live UAV, over all
cells — cells inside obstacles count in the area and can never be covered; the thresholds
are also tracked over the coverable cells alone),
instantaneous coverage, live UAVs, time out of the mission area (per UAV),
minimum pairwise separation, obstacle entries and time inside obstacles.

Per run (docs/outputs.md): duplicated coverage — of the coverable cells entering a UAV's
sensor disk (not under its disk the tick before), those some UAV sensed within the last
``params.duplicate_window`` seconds, or that another UAV enters at the same tick; and the
staleness of the agents' maps — per answer, the cells ever within Rs of a live UAV (obstacle
cells included, as a map marks them) less the cells the answering agent's map knows.
:func:`neighbour_age_summary` turns the agents' neighbour-age histograms into the summary's
values.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from antiflock_agents.geometry import Grid, Obstacle
from antiflock_agents.params import Params

__all__ = ["STALENESS_BINS", "THRESHOLDS", "GroundTruth", "Recent", "TickMetrics", "nearest_rank",
           "neighbour_age_summary"]

THRESHOLDS = (0.90, 0.95, 0.99)
STALENESS_BINS = 1000  # map staleness p99: bins of 1/1000 of the grid's cells
_NEVER = -(2**62)  # last_sensed of a cell no UAV has sensed


@dataclass(frozen=True, slots=True)
class TickMetrics:
    tick: int
    t: float
    coverage: float
    instantaneous: float
    alive: int
    min_separation: float  # inf with fewer than two live UAVs
    out_of_area: int  # live UAVs outside the area at this tick
    entered_obstacle: tuple[int, ...]  # UAVs that entered an obstacle at this tick
    left_area: tuple[int, ...]  # UAVs that crossed out of the area at this tick
    reached: tuple[float, ...] = ()  # coverage thresholds first reached at this tick
    too_close: tuple[tuple[int, int, float], ...] = ()  # pairs that came closer than the separation now


@dataclass(slots=True)
class GroundTruth:
    params: Params
    grid: Grid
    obstacles: Sequence[Obstacle]
    n: int
    covered: npt.NDArray[np.bool_] = field(init=False)
    coverable: npt.NDArray[np.bool_] = field(init=False)
    out_ticks: npt.NDArray[np.int64] = field(init=False)
    obstacle_ticks: npt.NDArray[np.int64] = field(init=False)
    intrusions: npt.NDArray[np.int64] = field(init=False)
    min_separation: float = math.inf
    reached: dict[float, float | None] = field(init=False)
    reached_free: dict[float, float | None] = field(init=False)  # thresholds of the coverable cells
    _inside: npt.NDArray[np.bool_] = field(init=False)
    _outside: npt.NDArray[np.bool_] = field(init=False)
    separation_violations: int = 0
    _close: set[tuple[int, int]] = field(default_factory=set)
    _n_coverable: int = field(init=False)
    # cells ever within Rs of a live UAV, obstacle cells included (what an agent's map can know)
    sensed: npt.NDArray[np.bool_] = field(init=False)
    n_sensed: int = 0
    last_sensed: npt.NDArray[np.int64] = field(init=False)  # per cell the last tick a UAV sensed it
    coverage_entries: int = 0  # coverable cells entering a live UAV's sensor disk, over the run
    duplicated_entries: int = 0  # of them, sensed within the window before, or entered by two UAVs at once
    _window: int = field(init=False)  # duplicate_window in ticks
    _obstructed: bool = field(init=False)  # some cells are not coverable
    _prev_keys: npt.NDArray[np.intp] = field(init=False)  # uav · cells + cell of the previous tick's disks
    staleness_cells: int = 0  # sum over answers of (sensed cells − cells the agent's map knows)
    staleness_samples: int = 0
    staleness_clamped: int = 0  # answers claiming to know more cells than were ever sensed
    staleness_hist: list[int] = field(init=False)  # per 1/STALENESS_BINS of the grid's cells

    def __post_init__(self) -> None:
        g = self.grid
        self.coverable = np.ones(g.size, dtype=bool)
        for ob in self.obstacles:
            self.coverable &= ~ob.contains_many(g.cx, g.cy)
        self._n_coverable = int(np.count_nonzero(self.coverable))  # obstacles are static
        self._obstructed = self._n_coverable < g.size
        self.covered = np.zeros(g.size, dtype=bool)
        self.sensed = np.zeros(g.size, dtype=bool)
        self.last_sensed = np.full(g.size, _NEVER, dtype=np.int64)
        self._window = round(self.params.duplicate_window / self.params.T)
        self._prev_keys = np.zeros(0, dtype=np.intp)
        self.staleness_hist = [0] * (STALENESS_BINS + 1)
        self.resize(self.n)
        self.reached = {th: None for th in THRESHOLDS}
        self.reached_free = {th: None for th in THRESHOLDS}

    def resize(self, n: int) -> None:
        """Grow the per-UAV counters when UAVs are spawned mid-run."""
        old = getattr(self, "out_ticks", np.zeros(0, np.int64)).size
        pad = max(0, n - old)
        z = np.zeros(pad, np.int64)
        zb = np.zeros(pad, bool)
        if old == 0:
            self.out_ticks, self.obstacle_ticks, self.intrusions = z.copy(), z.copy(), z.copy()
            self._inside, self._outside = zb.copy(), zb.copy()
        else:
            self.out_ticks = np.concatenate([self.out_ticks, z])
            self.obstacle_ticks = np.concatenate([self.obstacle_ticks, z])
            self.intrusions = np.concatenate([self.intrusions, z])
            self._inside = np.concatenate([self._inside, zb])
            self._outside = np.concatenate([self._outside, zb])
        self.n = max(self.n, n)

    def update(self, tick: int, x: np.ndarray, y: np.ndarray, alive: np.ndarray) -> TickMetrics:
        p, g = self.params, self.grid
        now = np.zeros(g.size, dtype=bool)
        live = np.flatnonzero(alive)
        disks = [g.disk_indices(float(x[i]), float(y[i]), p.Rs) for i in live]
        if disks:
            cells = np.concatenate(disks)
            now[cells] = True
            keys = np.repeat(live * g.size, [d.size for d in disks])
            keys += cells
            self._duplicates(tick, cells, keys)
            self.last_sensed[cells] = tick
        else:
            self._prev_keys = self._prev_keys[:0]
        self.sensed |= now
        self.n_sensed = int(np.count_nonzero(self.sensed))
        now &= self.coverable
        self.covered |= now
        total = g.size
        n_cov = np.count_nonzero(self.covered)
        cov = float(n_cov) / total
        free = float(n_cov) / max(1, self._n_coverable)
        inst = float(np.count_nonzero(now)) / total
        outside = alive & ((x < 0) | (x > p.area_w) | (y < 0) | (y > p.area_h))
        self.out_ticks += outside
        left = tuple(int(i) for i in np.flatnonzero(outside & ~self._outside))
        self._outside = outside
        inside = np.zeros(self.n, dtype=bool)
        for ob in self.obstacles:
            inside |= ob.contains_many(x, y)
        inside &= alive
        entered = tuple(int(i) for i in np.flatnonzero(inside & ~self._inside))
        self.intrusions += inside & ~self._inside
        self.obstacle_ticks += inside
        self._inside = inside
        sep = math.inf
        close_now: set[tuple[int, int]] = set()
        new_close: list[tuple[int, int, float]] = []
        if live.size >= 2:
            dx = x[live][:, None] - x[live][None, :]
            dy = y[live][:, None] - y[live][None, :]
            d = np.hypot(dx, dy)
            d[np.diag_indices_from(d)] = np.inf
            sep = float(d.min())
            if sep < p.separation:
                for a, b in zip(*np.nonzero(np.triu(d < p.separation, 1)), strict=True):
                    pair = (int(live[a]), int(live[b]))
                    close_now.add(pair)
                    if pair not in self._close:
                        new_close.append((*pair, float(d[a, b])))
        self.separation_violations += len(new_close)
        self._close = close_now
        self.min_separation = min(self.min_separation, sep)
        t = tick * p.T
        now_reached = []
        for th in THRESHOLDS:
            if self.reached[th] is None and cov >= th:
                self.reached[th] = t
                now_reached.append(th)
            if self.reached_free[th] is None and free >= th:
                self.reached_free[th] = t
        return TickMetrics(tick, t, cov, inst, int(live.size), sep, int(outside.sum()), entered, left,
                           tuple(now_reached), tuple(new_close))

    def _duplicates(self, tick: int, cells: np.ndarray, keys: np.ndarray) -> None:
        """Count tick ``tick``'s entries: the coverable cells of each live UAV's disk that were
        not in its disk at the previous tick (all of them if it was not flying then), and of
        those the duplicated ones: sensed by any UAV within ``duplicate_window`` before this
        tick, or entered by several UAVs at once (all of those entries but one). ``keys``:
        ``uav · cells + cell`` of each of ``cells``, ascending (a disk's cells come in order)."""
        prev = self._prev_keys
        if prev.size:
            pos = np.searchsorted(prev, keys)
            np.minimum(pos, prev.size - 1, out=pos)
            entering = cells[prev[pos] != keys]
        else:
            entering = cells
        self._prev_keys = keys
        if self._obstructed:
            entering = entering[self.coverable[entering]]
        if entering.size == 0:
            return
        self.coverage_entries += int(entering.size)
        recent = self.last_sensed[entering] >= tick - self._window
        dup = int(np.count_nonzero(recent))
        fresh = entering[~recent] if dup else entering
        if fresh.size > 1:  # a cell entered by k UAVs at once: k − 1 duplicated entries
            fresh = np.sort(fresh)
            dup += int(np.count_nonzero(fresh[1:] == fresh[:-1]))
        self.duplicated_entries += dup

    def map_staleness(self, known: Iterable[int]) -> None:
        """The answers of the tick last measured: each agent's map knows ``known`` cells; the
        cells it does not know that were sensed are ``n_sensed − known`` (an honest map only
        holds real sensing: it never knows a cell that was not sensed; a larger claim counts as
        0 and in ``staleness_clamped``)."""
        n, size, hist = self.n_sensed, self.grid.size, self.staleness_hist
        for kn in known:
            s = n - kn
            if s < 0:
                self.staleness_clamped += 1
                s = 0
            self.staleness_cells += s
            self.staleness_samples += 1
            hist[s * STALENESS_BINS // size] += 1

    def run_metrics(self) -> dict[str, Any]:
        """The summary's per-run values of duplicated coverage and map staleness (docs/outputs.md)."""
        size, ns = self.grid.size, self.staleness_samples
        p99 = nearest_rank(self.staleness_hist, 0.99)
        return {
            "duplicated_coverage": (self.duplicated_entries / self.coverage_entries if self.coverage_entries
                                    else None),
            "duplicated_entries": self.duplicated_entries,
            "coverage_entries": self.coverage_entries,
            "duplicate_window_s": self.params.duplicate_window,
            "map_staleness_mean": self.staleness_cells / ns / size if ns else None,
            "map_staleness_cells_mean": self.staleness_cells / ns if ns else None,
            "map_staleness_p99": min(1.0, (p99 + 1) / STALENESS_BINS) if p99 is not None else None,
            "map_staleness_samples": ns,
            "map_staleness_clamped": self.staleness_clamped,
        }

    @property
    def coverage(self) -> float:
        return float(np.count_nonzero(self.covered)) / self.grid.size

    @property
    def max_coverage(self) -> float:
        """The best AC(t) can get: cells inside obstacles are never covered."""
        return self._n_coverable / self.grid.size

    def out_of_area_s(self) -> list[float]:
        return [float(v) * self.params.T for v in self.out_ticks]


def nearest_rank(hist: Sequence[int], q: float) -> int | None:
    """The bin of the ``q`` quantile of a histogram by the nearest-rank rule: the first bin
    at which the cumulative count reaches ⌈q·n⌉ (None for an empty histogram)."""
    n = sum(hist)
    if n <= 0:
        return None
    rank = max(1, math.ceil(q * n))
    acc = 0
    for b, c in enumerate(hist):
        acc += c
        if acc >= rank:
            return b
    return len(hist) - 1  # not reached: counts are non-negative


def neighbour_age_summary(hists: Iterable[tuple[Sequence[int], int]], T: float, overflow: int) -> dict[str, Any]:
    """The swarm's neighbour-pose ages from its agents' histograms: each ``(counts, total)``
    holds counts of ages 0 … ``overflow − 1`` ticks and one bin of ages ≥ ``overflow``, and
    the exact sum of the ages. Mean exact; p99 by nearest rank, None when it falls in the
    overflow bin (docs/outputs.md)."""
    summed = [0] * (overflow + 1)
    total = uavs = 0
    for counts, s in hists:
        uavs += 1
        total += s
        for b, c in enumerate(counts):
            summed[b] += c
    n = sum(summed)
    p99 = nearest_rank(summed, 0.99)
    if p99 is not None and p99 >= overflow:
        p99 = None
    while summed and summed[-1] == 0:
        summed.pop()
    return {
        "neighbour_age_uavs": uavs,
        "neighbour_age_samples": n,
        "neighbour_age_ticks_mean": total / n if n else None,
        "neighbour_age_s_mean": round(total / n * T, 6) if n else None,
        "neighbour_age_ticks_p99": p99,
        "neighbour_age_s_p99": round(p99 * T, 6) if p99 is not None else None,
        "neighbour_age_overflow": summed[overflow] if len(summed) > overflow else 0,
        "neighbour_age_ticks_hist": summed,
    }


class Recent:
    """The last ``size`` values added (a ring buffer, its memory fixed from the start):
    percentiles of a long run's timings without a list that grows with it."""

    __slots__ = ("_buf", "_n")

    def __init__(self, size: int) -> None:
        self._buf = np.empty(size, dtype=np.float64)
        self._n = 0

    def add(self, value: float) -> None:
        self._buf[self._n % self._buf.size] = value
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._buf.size)

    def values(self) -> npt.NDArray[np.float64]:
        return self._buf[:len(self)]
