"""Shortest paths of a vehicle with a bounded turning radius r (Dubins, 1957), for the
benchmarks' yardsticks.

From a pose (x, y, heading) to a pose, the shortest path at constant speed is one of six
words: LSL, RSR, LSR, RSL, RLR, LRL, where L and R are arcs of radius r (left: counter-
clockwise) and S a straight. ``paths`` gives each word's three parts (arcs in radians, the
straight in units of r), in closed form in the frame of the straight line between the two
points; ``length`` the shortest, in metres. Everything is vectorised (numpy broadcasting).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["WORDS", "first_turn", "length", "paths"]

TAU = 2.0 * math.pi
# the sign of each part's turn: +1 left, −1 right, 0 straight
WORDS = ((1, 0, 1), (-1, 0, -1), (1, 0, -1), (-1, 0, 1), (-1, 1, -1), (1, -1, 1))


_EPS = 1e-9  # rad: an arc rounded just below a full turn is no turn


def paths(x0: Any, y0: Any, h0: Any, x1: Any, y1: Any, h1: Any, r: float,
          slack: float = _EPS) -> npt.NDArray[np.float64]:
    """Every word's parts (t, p, q), shape (6, 3, …broadcast shape); NaN where a word does
    not exist. Arcs are in [−slack, 2π − slack). The default slack is a hair, so that an arc
    of 0 that rounding puts just below 2π is not taken for a full turn. A larger one is for
    steering: a vehicle that flies in steps overshoots a turn's end by a little, the exact
    path then loops back (2πr longer), and the small turn back is what is meant."""

    def _mod(v: Any) -> Any:
        return np.mod(v + slack, TAU) - slack

    dx = np.asarray(x1, float) - np.asarray(x0, float)
    dy = np.asarray(y1, float) - np.asarray(y0, float)
    d = np.hypot(dx, dy) / r
    th = np.arctan2(dy, dx)
    a, b = _mod(np.asarray(h0, float) - th), _mod(np.asarray(h1, float) - th)
    d, a, b = np.broadcast_arrays(d, a, b)
    sa, sb, ca, cb = np.sin(a), np.sin(b), np.cos(a), np.cos(b)
    cab = np.cos(a - b)
    out = np.full((6, 3, *d.shape), np.nan)
    with np.errstate(invalid="ignore"):
        p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)  # LSL
        tmp = np.arctan2(cb - ca, d + sa - sb)
        out[0] = np.where(p2 >= 0, [_mod(-a + tmp), np.sqrt(p2), _mod(b - tmp)], np.nan)
        p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)  # RSR
        tmp = np.arctan2(ca - cb, d - sa + sb)
        out[1] = np.where(p2 >= 0, [_mod(a - tmp), np.sqrt(p2), _mod(-b + tmp)], np.nan)
        p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)  # LSR
        p = np.sqrt(p2)
        tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
        out[2] = np.where(p2 >= 0, [_mod(-a + tmp), p, _mod(-b + tmp)], np.nan)
        p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)  # RSL
        p = np.sqrt(p2)
        tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
        out[3] = np.where(p2 >= 0, [_mod(a - tmp), p, _mod(b - tmp)], np.nan)
        c = (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8  # RLR
        p = _mod(TAU - np.arccos(np.clip(c, -1, 1)))
        t = _mod(a - np.arctan2(ca - cb, d - sa + sb) + p / 2)
        out[4] = np.where(np.abs(c) <= 1, [t, p, _mod(a - b - t + p)], np.nan)
        c = (6 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8  # LRL
        p = _mod(TAU - np.arccos(np.clip(c, -1, 1)))
        t = _mod(-a - np.arctan2(ca - cb, d + sa - sb) + p / 2)
        out[5] = np.where(np.abs(c) <= 1, [t, p, _mod(b - a - t + p)], np.nan)
    return out


def length(x0: Any, y0: Any, h0: Any, x1: Any, y1: Any, h1: Any, r: float,
           slack: float = _EPS) -> npt.NDArray[np.float64]:
    """The shortest path's length, m (broadcast shape; NaN where an input is NaN)."""
    w = np.abs(paths(x0, y0, h0, x1, y1, h1, r, slack))
    lens = np.where(np.isnan(w).any(axis=1), np.inf, np.nansum(w, axis=1))
    bad = np.isnan(np.asarray(x0, float) + np.asarray(y0, float) + np.asarray(h0, float)
                   + np.asarray(x1, float) + np.asarray(y1, float) + np.asarray(h1, float))
    return np.asarray(np.where(bad, np.nan, lens.min(axis=0) * r))


_SLACK = 0.06  # rad: for steering, an arc this far the wrong way is a short one back, not a full loop


_U = np.linspace(-1.0, 1.0, 9)


def first_turn(x: float, y: float, h: float, x1: float, y1: float, h1: float, r: float,
               step: float) -> tuple[float, float]:
    """How hard to turn now (−1…1 of the full rate, + left) to follow the shortest path to
    (x1, y1, h1) with a step of ``step`` m (the position moves on the heading at the step's
    start, as ``sim_world.kinematics`` integrates), and the path's length from here: of nine
    turn rates, the one whose next pose leaves the shortest path."""
    xs, ys = x + step * math.cos(h), y + step * math.sin(h)
    after = length(np.full(_U.shape, xs), np.full(_U.shape, ys), h + _U * step / r, x1, y1, h1, r, _SLACK)
    here = float(length(x, y, h, x1, y1, h1, r, _SLACK))
    return float(_U[int(np.argmin(after))]), here
