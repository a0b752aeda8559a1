"""Ground-truth metrics, computed by the world from true poses (never from agents).

Per tick: cumulative coverage AC(t) (cells ever within Rs of a live UAV, over all
cells — cells inside obstacles count in the area and can never be covered; the thresholds
are also tracked over the coverable cells alone),
instantaneous coverage, live UAVs, time out of the mission area (per UAV),
minimum pairwise separation, obstacle entries and time inside obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from antiflock_agents.geometry import Grid, Obstacle
from antiflock_agents.params import Params

__all__ = ["THRESHOLDS", "GroundTruth", "TickMetrics"]

THRESHOLDS = (0.90, 0.95, 0.99)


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

    def __post_init__(self) -> None:
        g = self.grid
        self.coverable = np.ones(g.size, dtype=bool)
        for ob in self.obstacles:
            self.coverable &= ~ob.contains_many(g.cx, g.cy)
        self._n_coverable = int(np.count_nonzero(self.coverable))  # obstacles are static
        self.covered = np.zeros(g.size, dtype=bool)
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
        for i in live:
            now[g.disk_indices(float(x[i]), float(y[i]), p.Rs)] = True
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

    @property
    def coverage(self) -> float:
        return float(np.count_nonzero(self.covered)) / self.grid.size

    @property
    def max_coverage(self) -> float:
        """The best AC(t) can get: cells inside obstacles are never covered."""
        return self._n_coverable / self.grid.size

    def out_of_area_s(self) -> list[float]:
        return [float(v) * self.params.T for v in self.out_ticks]
