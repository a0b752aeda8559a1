"""Safe flight under the turn-rate limit: committed escape circles and a filter on w.

Theory of operation (docs/safety.md has the full argument and its assumptions)
------------------------------------------------------------------------------
Under eq. 1 a UAV that turns at full rate, w = ±w_max, forever visits points of one circle:
its left (+1) or right (−1) *escape circle*, radius ρ = vT / (2 sin(T w_max / 2)), centre
fixed in the heading frame at (vT/2, ±vT / (2 tan(T w_max / 2))). Between ticks it flies
chords of that circle, inside its disc.

Each UAV *commits* to one side s. Its committed circle C is the side-s escape circle of its
current state; it broadcasts s and its command with its pose, so a receiver can compute the
sender's next committed circle exactly. Whatever w is flown, C moves by at most δ per tick
(:func:`drift_bound`, ≈ 2vT), and not at all under w = s·w_max (loitering).

Static rule: C stays *clear* — its disc inside the area and ``clearance`` from obstacles.
Pair rule, for every heard neighbour j whose committed circle Ĉ_j is ``a`` ticks old, so
that j's true circle lies within r = δ·a of Ĉ_j: the new circle C' either keeps
|C' − Ĉ_j| − 2ρ ≥ separation + r (*strict*), or moves away from the whole ball B(Ĉ_j, r),
i.e. no point of the ball is closer to C' than to C (*yielding*). Loitering (C' = C) always
satisfies both rules, so a safe command always exists; the filter returns the closest one
to the anti-flocking command. By induction over ticks, two UAVs that apply the rule to each
other keep their discs ``separation`` apart, hence themselves.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from .geometry import Circle, Obstacle, Rect
from .params import Params

__all__ = [
    "HeardPose",
    "SafetyFilter",
    "circle_centre",
    "circle_margin",
    "committed_circles",
    "drift_bound",
    "escape_circles",
    "escape_radius",
    "first_contact_gap",
    "initial_side",
    "pair_gap",
]

F = npt.NDArray[np.float64]
_TOL = 1e-6  # metres: floating-point slack on "clear" (the world's numpy vs math.cos)


class HeardPose(Protocol):
    """What the filter needs of a neighbour (``api.Neighbour`` is one)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def phi(self) -> float: ...
    @property
    def w(self) -> float: ...
    @property
    def side(self) -> int: ...
    @property
    def age_ticks(self) -> int: ...


def escape_radius(p: Params) -> float:
    return p.v * p.T / (2.0 * math.sin(p.T * p.w_max / 2.0))


def _offsets(p: Params) -> tuple[float, float]:
    d = p.T * p.w_max
    return p.v * p.T / 2.0, p.v * p.T / (2.0 * math.tan(d / 2.0))


def circle_centre(p: Params, x: float, y: float, phi: float, side: int) -> tuple[float, float]:
    a, b = _offsets(p)
    c, s = math.cos(phi), math.sin(phi)
    return x + a * c - side * b * s, y + a * s + side * b * c


def _centres_many(p: Params, x: F | float, y: F | float, phi: F, side: int) -> tuple[F, F]:
    """``circle_centre`` over arrays of headings (and positions)."""
    a, b = _offsets(p)
    c, s = np.cos(phi), np.sin(phi)
    return x + a * c - side * b * s, y + a * s + side * b * c


def escape_circles(p: Params, x: float, y: float, phi: float) -> list[tuple[float, float]]:
    """Centres of the left (+1) and right (−1) escape circles of state (x, y, φ)."""
    return [circle_centre(p, x, y, phi, 1), circle_centre(p, x, y, phi, -1)]


def next_state(p: Params, x: float, y: float, phi: float, w: float) -> tuple[float, float, float]:
    """Eq. 1 as the world applies it (w clamped to ±w_max; the position uses the heading at t)."""
    w = min(p.w_max, max(-p.w_max, w))
    return x + p.v * p.T * math.cos(phi), y + p.v * p.T * math.sin(phi), phi + p.T * w


def drift_bound(p: Params) -> float:
    """δ: the most a committed circle's centre moves in one tick, over |w| ≤ w_max."""
    a, b = _offsets(p)
    tw = p.T * np.linspace(-p.w_max, p.w_max, 4001)
    dx = p.v * p.T + (np.cos(tw) - 1.0) * a - np.sin(tw) * b
    dy = np.sin(tw) * a + (np.cos(tw) - 1.0) * b
    return float(np.hypot(dx, dy).max()) * (1.0 + 1e-9) + 1e-9


def committed_circles(p: Params, n: HeardPose, *, both: bool = False) -> list[tuple[float, float]]:
    """The neighbour's committed circle after the command it broadcast (both escape circles
    when it has not committed to a side, side 0, or when ``both``)."""
    x1, y1, phi1 = next_state(p, n.x, n.y, n.phi, n.w)
    sides = (n.side,) if n.side in (1, -1) and not both else (1, -1)
    return [circle_centre(p, x1, y1, phi1, s) for s in sides]


def pair_gap(p: Params, c1: tuple[float, float], c2: tuple[float, float]) -> float:
    """Distance between the two escape discs (negative when they overlap)."""
    return math.hypot(c1[0] - c2[0], c1[1] - c2[1]) - 2.0 * escape_radius(p)


def _obstacle_distance(ob: Obstacle, x: F, y: F) -> F:
    """Distance from each point to the obstacle (0 inside), vectorised where it can be."""
    if isinstance(ob, Circle):
        return np.maximum(np.hypot(x - ob.cx, y - ob.cy) - ob.r, 0.0)
    if isinstance(ob, Rect):
        dx = np.maximum(np.maximum(ob.xmin - x, x - ob.xmax), 0.0)
        dy = np.maximum(np.maximum(ob.ymin - y, y - ob.ymax), 0.0)
        return np.hypot(dx, dy)
    out = np.empty(np.shape(x))
    for i, (px, py) in enumerate(zip(np.ravel(x), np.ravel(y), strict=True)):
        if ob.contains(float(px), float(py)):
            out.flat[i] = 0.0
        else:
            sx, sy = ob.nearest_surface_point(float(px), float(py))
            out.flat[i] = math.hypot(px - sx, py - sy)
    return out


def _static_margin(p: Params, obstacles: Sequence[Obstacle], cx: F, cy: F, r: float) -> F:
    m = np.minimum(np.minimum(cx - r, p.area_w - cx - r), np.minimum(cy - r, p.area_h - cy - r))
    for ob in obstacles:
        m = np.minimum(m, _obstacle_distance(ob, cx, cy) - r - p.clearance)
    return m


def circle_margin(p: Params, obstacles: Sequence[Obstacle], cx: float, cy: float, r: float) -> float:
    """How much room the disc (cx, cy, r) has: ≥ 0 means inside the area and ``clearance``
    from every obstacle."""
    return float(_static_margin(p, obstacles, np.array([cx]), np.array([cy]), r)[0])


def initial_side(p: Params, obstacles: Sequence[Obstacle], x: float, y: float, phi: float) -> int:
    """The side a UAV commits to on its first decision: the roomier escape circle (left on a tie)."""
    rho = escape_radius(p)
    (lx, ly), (rx, ry) = escape_circles(p, x, y, phi)
    return 1 if circle_margin(p, obstacles, lx, ly, rho) >= circle_margin(p, obstacles, rx, ry, rho) else -1


def _extremal_sequences(p: Params, steps: int) -> F:
    """Turn-rate sequences with up to two switches between −w_max, 0 and +w_max."""
    levels = (-p.w_max, 0.0, p.w_max)
    seqs = set()
    for a, b, c in itertools.product(levels, repeat=3):
        for i in range(steps + 1):
            for j in range(i, steps + 1):
                seqs.add((a,) * i + (b,) * (j - i) + (c,) * (steps - j))
    return np.array(sorted(seqs))


def _reachable_centres(p: Params, x: float, y: float, phi: float, ws: F) -> F:
    n = ws.shape[0]
    X, Y, P = np.full(n, x), np.full(n, y), np.full(n, phi)
    for k in range(ws.shape[1]):
        X, Y, P = X + p.v * p.T * np.cos(P), Y + p.v * p.T * np.sin(P), P + p.T * ws[:, k]
    return np.concatenate([np.stack(_centres_many(p, X, Y, P, side), 1) for side in (1, -1)])


def first_contact_gap(p: Params, latency_ticks: int, headings: int = 48) -> float:
    """The first-contact bound, searched: the smallest escape-disc gap two UAVs can reach at
    their first checked decision when they were ``Rc`` apart one tick before coming into
    range. With a latency of L ticks each takes L + 1 decisions unaware of the other (any
    turn rates, either side). Searched over a grid of ``headings`` × ``headings`` and over
    the extremal turn-rate sequences (up to two switches between −w_max, 0, +w_max) — a
    numerical bound, not a proof. The pair rule needs it ≥ ``separation``."""
    ws = _extremal_sequences(p, latency_ticks + 1)
    grid = np.linspace(-math.pi, math.pi, headings, endpoint=False)
    A = [_reachable_centres(p, 0.0, 0.0, h, ws) for h in grid]
    B = [_reachable_centres(p, p.Rc, 0.0, h, ws) for h in grid]
    best = math.inf
    for a in A:
        for b in B:
            best = min(best, float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min())))
    return best - 2.0 * escape_radius(p)


@dataclass
class SafetyFilter:
    params: Params
    obstacles: Sequence[Obstacle]
    candidates: int = 21
    side: int = 0  # committed side: +1 left, −1 right, 0 before the first decision
    filtered: int = field(default=0, init=False)  # ticks on which the command was changed
    lost: int = field(default=0, init=False)  # ticks with no statically clear circle (invariant lost)
    swaps: int = field(default=0, init=False)  # side changes
    _strict_until: int = field(default=0, init=False)  # after a side change: no yielding moves before this tick

    def __post_init__(self) -> None:
        p = self.params
        self.rho = escape_radius(p)
        self.delta = drift_bound(p)
        n = self.candidates
        self.grid = np.array([p.w_max * (2.0 * i / (n - 1) - 1.0) for i in range(n)])

    def _centres(self, x1: float, y1: float, phi: float, w: F, side: int) -> tuple[F, F]:
        """Side-``side`` circle centres of the next states (x1, y1, φ + T·w) for each w."""
        return _centres_many(self.params, x1, y1, phi + self.params.T * w, side)

    def _pair_ok(self, cx: F, cy: F, c0: tuple[float, float], balls: F, *,
                 yielding: bool = True) -> npt.NDArray[np.bool_]:
        """Candidates (cx, cy) that satisfy the pair rule against every ball (qx, qy, r)."""
        if balls.size == 0:
            return np.ones(cx.shape, dtype=bool)
        qx, qy, r = balls[:, 0][None, :], balls[:, 1][None, :], balls[:, 2][None, :]
        strict = np.hypot(cx[:, None] - qx, cy[:, None] - qy) - 2.0 * self.rho >= self.params.separation + r
        if not yielding:
            stay = (np.abs(cx - c0[0]) < 1e-9) & (np.abs(cy - c0[1]) < 1e-9)
            return np.asarray(strict.all(axis=1) | stay)
        dx, dy = (cx - c0[0])[:, None], (cy - c0[1])[:, None]
        dn2 = dx * dx + dy * dy
        away = dx * (qx - c0[0]) + dy * (qy - c0[1]) + r * np.sqrt(dn2) <= dn2 / 2.0 + 1e-9
        return np.asarray((strict | away).all(axis=1))

    def filter(self, x: float, y: float, phi: float, w_nom: float,
               neighbours: Sequence[HeardPose] = (), tick: int = 0) -> float:
        """The safe turn rate closest to ``w_nom``; updates :attr:`side`."""
        p = self.params
        first = self.side == 0
        if first:
            self.side = initial_side(p, self.obstacles, x, y, phi)
        s = self.side
        x1, y1, _ = next_state(p, x, y, phi, 0.0)  # the next position does not depend on w
        c0 = circle_centre(p, x, y, phi, s)
        heard = [(qx, qy, max(n.age_ticks, 0)) for n in neighbours for qx, qy in committed_circles(p, n)]
        balls = np.array([(qx, qy, self.delta * a) for qx, qy, a in heard]).reshape(-1, 3)
        w_nom = min(p.w_max, max(-p.w_max, w_nom))
        ws = np.unique(np.concatenate([self.grid, [w_nom, s * p.w_max]]))
        ws = ws[np.lexsort((ws, np.abs(ws - w_nom)))]  # closest to the command first
        cx, cy = self._centres(x1, y1, phi, ws, s)
        ok = (_static_margin(p, self.obstacles, cx, cy, self.rho) >= -_TOL) \
            & self._pair_ok(cx, cy, c0, balls, yielding=tick >= self._strict_until)
        best = int(np.argmax(ok)) if ok.any() else None
        if not first and (best is None or best > 0):
            # the other side, if it lets the UAV fly closer to the command. Neighbours keep
            # reasoning about the old circle until they hear of the change, so the new one
            # must be clear of each by separation + δ·(2a − 1), and of both of a neighbour's
            # circles, which may change sides at the same tick (docs/safety.md, side changes)
            swap_balls = np.array([(qx, qy, self.delta * max(2 * n.age_ticks - 1, 0)) for n in neighbours
                                   for qx, qy in committed_circles(p, n, both=True)]).reshape(-1, 3)
            ox, oy = self._centres(x1, y1, phi, ws, -s)
            other = (_static_margin(p, self.obstacles, ox, oy, self.rho) >= -_TOL) \
                & self._pair_ok(ox, oy, c0, swap_balls, yielding=False)
            if other.any():
                j = int(np.argmax(other))
                if best is None or j < best:
                    self.side, best = -s, j
                    self.swaps += 1
                    # until every neighbour has heard of it, no yielding moves: strict or loiter
                    self._strict_until = tick + max((a for _, _, a in heard), default=1)
        if best is None:
            # the static invariant does not hold (e.g. a start with no clear circle): do the
            # best for the static margin on either side and count it
            self.lost += 1
            margins = [(float(m), i, side) for side in (s, -s)
                       for i, m in enumerate(_static_margin(p, self.obstacles, *self._centres(x1, y1, phi, ws, side),
                                                            self.rho))]
            _, best, self.side = max(margins)
        w = float(ws[best])
        if w != w_nom:
            self.filtered += 1
        return w
