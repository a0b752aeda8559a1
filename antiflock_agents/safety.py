"""Safe flight under the turn-rate limit: a filter on w that never gives up an escape circle.

Theory of operation
-------------------
Under eq. 1 a UAV that turns at full rate, w = ±w_max, forever visits points of one circle:
its left or right *escape circle*, of radius ρ = vT / (2 sin(T w_max / 2)), whose centre is
fixed in the UAV's heading frame at (vT/2, ±vT / (2 tan(T w_max / 2))). Between ticks it
flies chords of that circle, which lie inside the circle's disc. Call a circle *clear* when
its disc lies inside the mission area (less ``margin``) and keeps ``clearance`` from every
obstacle.

Invariant: at least one escape circle of the UAV's state is clear. The next position does
not depend on w (eq. 1 moves along the current heading), and it lies on both current
circles; so turning at full rate towards the clear one keeps that very circle — the
invariant can always be kept. The filter takes the nominal command of the anti-flocking law
and returns the closest w (on a grid of candidates) whose next state still has a clear
circle; the chord flown meanwhile lies inside the current clear disc. Hence, as long as the
invariant held once: the UAV never enters an (inflated) obstacle and never leaves the area.

Assumptions, and where the guarantee is lost: exact kinematics (the world's eq. 1) and a
known, static map of obstacles; an initial state that satisfies the invariant (a UAV
started heading out 10 m from the edge has no clear circle; the filter then does its best,
maximising the margin, and the world counts what happens). Neighbours are *not* covered by
this guarantee yet: the filter keeps its circle away from each neighbour's last heard
position, inflated by how far that neighbour can have flown since (pose age), which is a
heuristic; separation violations are recorded by the world and reported.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .geometry import Obstacle
from .params import Params

__all__ = ["SafetyFilter", "circle_margin", "escape_circles", "escape_radius"]


def escape_circles(p: Params, x: float, y: float, phi: float) -> list[tuple[float, float]]:
    """Centres of the left (+) and right (−) escape circles of state (x, y, φ)."""
    d = p.T * p.w_max
    a = p.v * p.T / 2.0
    b = p.v * p.T / (2.0 * math.tan(d / 2.0))
    c, s = math.cos(phi), math.sin(phi)
    return [(x + a * c - side * b * s, y + a * s + side * b * c) for side in (1.0, -1.0)]


def escape_radius(p: Params) -> float:
    return p.v * p.T / (2.0 * math.sin(p.T * p.w_max / 2.0))


def _distance_to(ob: Obstacle, x: float, y: float) -> float:
    if ob.contains(x, y):
        return 0.0
    sx, sy = ob.nearest_surface_point(x, y)
    return math.hypot(x - sx, y - sy)


def circle_margin(p: Params, obstacles: Sequence[Obstacle], cx: float, cy: float, r: float,
                  neighbours: Sequence[tuple[float, float, float]] = (), margin: float = 0.0) -> float:
    """How much room the disc (cx, cy, r) has: ≥ 0 means clear of the area's edge (less
    ``margin``), of obstacles (by ``clearance``) and of neighbour discs (x, y, radius)."""
    m = min(cx - r - margin, p.area_w - margin - cx - r, cy - r - margin, p.area_h - margin - cy - r)
    for ob in obstacles:
        m = min(m, _distance_to(ob, cx, cy) - r - p.clearance)
    for nx, ny, nr in neighbours:
        m = min(m, math.hypot(cx - nx, cy - ny) - r - nr)
    return m


@dataclass
class SafetyFilter:
    params: Params
    obstacles: Sequence[Obstacle]
    candidates: int = 21

    def __post_init__(self) -> None:
        p = self.params
        self.rho = escape_radius(p)
        n = self.candidates
        self.grid = [p.w_max * (2.0 * i / (n - 1) - 1.0) for i in range(n)]
        self.filtered = 0  # ticks on which the nominal command was overridden
        self.lost = 0  # ticks on which no candidate kept a clear circle (invariant not held)

    def _best_margin(self, x: float, y: float, phi: float, nbrs: Sequence[tuple[float, float, float]]) -> float:
        return max(circle_margin(self.params, self.obstacles, cx, cy, self.rho, nbrs)
                   for cx, cy in escape_circles(self.params, x, y, phi))

    def filter(self, x: float, y: float, phi: float, w_nom: float,
               neighbours: Sequence[tuple[float, float, int]] = ()) -> float:
        """The safe turn rate closest to ``w_nom``. ``neighbours``: (x, y, age in ticks)."""
        p = self.params
        step = p.v * p.T
        x1, y1 = x + step * math.cos(phi), y + step * math.sin(phi)  # independent of w (eq. 1)
        # a neighbour's disc: the separation plus how far it can have flown since it was heard
        nbrs = [(nx, ny, p.separation + step * (age + 2)) for nx, ny, age in neighbours]
        order = sorted({w_nom, *self.grid}, key=lambda w: (abs(w - w_nom), w))
        for w in order:
            if self._best_margin(x1, y1, phi + p.T * w, nbrs) >= 0.0:
                if w != w_nom:
                    self.filtered += 1
                return w
        # no candidate keeps a clear circle with neighbours considered: keep the static one
        for w in order:
            if self._best_margin(x1, y1, phi + p.T * w, ()) >= 0.0:
                self.filtered += 1
                return w
        self.lost += 1
        return max(self.grid, key=lambda w: self._best_margin(x1, y1, phi + p.T * w, ()))
