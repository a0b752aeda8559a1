"""Target grid selection (§3.2): the benefit function (eq. 12), its argmax over the
candidate set (eq. 13) and the tie-break (eq. 14).

Candidate set P̃_i: cells strictly farther than Rs from the UAV and at least as close
to it as to every neighbour it has heard (compared on squared distances). If that set
is empty, every cell beyond Rs is a candidate; if that is empty too, every cell.

Ties: distances are in metres, so for far cells exp(−α‖p_i − p‖ − β‖p_i^s − p‖) is
below the float64 resolution of ρ and their benefits are *exactly* equal. Among the
cells of maximal benefit, eq. 14 takes the one needing the smallest turn |θ|; if
several need the same |θ|, the one to the right (clockwise, θ < 0 in our
counter-clockwise convention — the paper's "θ > 0" under its printed sign); then the
nearest; then the lowest flat index, so the choice is always unique.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from .geometry import Grid
from .params import Params

__all__ = ["benefit", "select_target"]


class _Workspace:
    """Preallocated per-grid buffers: on large grids, fresh temporaries per tick cost
    more (allocation, page faults) than the arithmetic."""

    __slots__ = ("a", "b", "cand", "d2", "lam", "tmpb")

    def __init__(self, n: int) -> None:
        self.d2 = np.empty(n)
        self.a = np.empty(n)
        self.b = np.empty(n)
        self.lam = np.empty(n)
        self.cand = np.empty(n, dtype=bool)
        self.tmpb = np.empty(n, dtype=bool)


_WS: dict[int, _Workspace] = {}


def _workspace(n: int) -> _Workspace:
    ws = _WS.get(n)
    if ws is None:
        ws = _WS[n] = _Workspace(n)
    return ws


def _benefit_into(ws: _Workspace, params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
                  px: float, py: float, sx: float, sy: float) -> None:
    """Eq. 12 for every cell into ``ws.lam``; squared distance to the UAV into ``ws.d2``."""
    d2, a, b, lam = ws.d2, ws.a, ws.b, ws.lam
    np.subtract(grid.cx, px, out=a)
    np.multiply(a, a, out=d2)
    np.subtract(grid.cy, py, out=a)
    np.multiply(a, a, out=a)
    np.add(d2, a, out=d2)
    np.subtract(grid.cx, sx, out=a)
    np.multiply(a, a, out=a)
    np.subtract(grid.cy, sy, out=b)
    np.multiply(b, b, out=b)
    np.add(a, b, out=a)
    np.sqrt(a, out=a)  # ‖p_i^s − p‖
    np.multiply(a, params.beta, out=a)
    np.sqrt(d2, out=b)  # ‖p_i − p‖
    np.multiply(b, -params.alpha, out=b)
    np.subtract(b, a, out=b)
    np.exp(b, out=b)
    np.multiply(b, 1.0 - params.rho, out=b)
    np.add(b, params.rho, out=b)
    # a stamp is k+1 for a visit at tick k, 0 for never: t − I^p = (k + 1 − stamp)·T
    np.subtract(tick + 1.0, stamps, out=lam)
    np.multiply(lam, params.T, out=lam)
    np.multiply(lam, b, out=lam)


def benefit(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
            px: float, py: float, sx: float, sy: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Eq. 12 for every cell; returns fresh arrays (λ, squared distance to the UAV)."""
    ws = _Workspace(grid.size)
    _benefit_into(ws, params, grid, stamps, tick, px, py, sx, sy)
    return ws.lam, ws.d2


def select_target(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
                  px: float, py: float, phi: float, prev_target: tuple[float, float],
                  neighbours: Sequence[tuple[float, float]],
                  excluded: npt.NDArray[np.bool_] | None = None) -> int:
    """Eqs. 12–14: the flat index of the next target cell."""
    ws = _workspace(grid.size)
    _benefit_into(ws, params, grid, stamps, tick, px, py, prev_target[0], prev_target[1])
    d2, lam, cand, tmpb = ws.d2, ws.lam, ws.cand, ws.tmpb
    rs2 = params.Rs * params.Rs
    np.greater(d2, rs2, out=cand)
    if excluded is not None:
        np.logical_and(cand, ~excluded, out=cand)
    if neighbours:
        # each neighbour tested only on the cells still candidates, nearest first (they
        # remove the most): the same float arithmetic per cell, so the same set
        idx = np.flatnonzero(cand)
        for qx, qy in sorted(neighbours, key=lambda q: (q[0] - px) ** 2 + (q[1] - py) ** 2):
            if not idx.size:
                break
            ex = grid.cx[idx] - qx
            ey = grid.cy[idx] - qy
            ex *= ex
            ey *= ey
            ex += ey
            idx = idx[ex >= d2[idx]]
        cand.fill(False)
        cand[idx] = True
    if not cand.any():
        np.greater(d2, rs2, out=cand)
        if excluded is not None:
            np.logical_and(cand, ~excluded, out=cand)
        if not cand.any():
            cand[:] = True if excluded is None else ~excluded
            if not cand.any():
                cand[:] = True
    np.logical_not(cand, out=tmpb)
    np.copyto(lam, -np.inf, where=tmpb)
    best = lam.max()
    np.equal(lam, best, out=tmpb)
    ties = np.flatnonzero(tmpb)
    if ties.size == 1:
        return int(ties[0])
    # eq. 14: smallest |θ| between the heading and the direction to the cell
    c, s = math.cos(phi), math.sin(phi)
    tx = grid.cx[ties] - px
    ty = grid.cy[ties] - py
    theta = np.arctan2(c * ty - s * tx, c * tx + s * ty)
    a = np.abs(theta)
    keep = a == a.min()
    if keep.sum() > 1 and (theta[keep] < 0).any():
        keep &= theta < 0  # prefer the target to the right (clockwise)
    ties, dd = ties[keep], d2[ties[keep]]
    return int(ties[np.argmin(dd)])  # argmin returns the first, i.e. lowest index, on ties
