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

    __slots__ = ("a", "b", "cand", "d2", "tmpb")

    def __init__(self, n: int) -> None:
        self.d2 = np.empty(n)
        self.a = np.empty(n)
        self.b = np.empty(n)
        self.cand = np.empty(n, dtype=bool)
        self.tmpb = np.empty(n, dtype=bool)


_WS: dict[int, _Workspace] = {}
_BLOCK = 20_000  # neighbours × cells below which the remaining neighbours are tested at once


def _workspace(n: int) -> _Workspace:
    ws = _WS.get(n)
    if ws is None:
        ws = _WS[n] = _Workspace(n)
    return ws


def _d2_into(out: npt.NDArray[np.float64], tmp: npt.NDArray[np.float64], grid: Grid, px: float, py: float) -> None:
    """Squared distance from (px, py) to every cell centre, into ``out``."""
    np.subtract(grid.cx, px, out=tmp)
    np.multiply(tmp, tmp, out=out)
    np.subtract(grid.cy, py, out=tmp)
    np.multiply(tmp, tmp, out=tmp)
    np.add(out, tmp, out=out)


def _benefit_of(params: Params, cx: npt.NDArray[np.float64], cy: npt.NDArray[np.float64],
                stamps: npt.NDArray[np.uint32], d2: npt.NDArray[np.float64], tick: int,
                sx: float, sy: float) -> npt.NDArray[np.float64]:
    """Eq. 12 for the cells whose centres, stamps and squared distances to the UAV are
    given (the whole grid, or the candidates alone: every cell's value is the same float
    arithmetic either way, so the same bits)."""
    a = cx - sx
    np.multiply(a, a, out=a)
    b = cy - sy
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
    lam = np.subtract(tick + 1.0, stamps)
    np.multiply(lam, params.T, out=lam)
    np.multiply(lam, b, out=lam)
    return lam


def benefit(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
            px: float, py: float, sx: float, sy: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Eq. 12 for every cell; returns fresh arrays (λ, squared distance to the UAV)."""
    d2, tmp = np.empty(grid.size), np.empty(grid.size)
    _d2_into(d2, tmp, grid, px, py)
    return _benefit_of(params, grid.cx, grid.cy, stamps, d2, tick, sx, sy), d2


def select_target(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
                  px: float, py: float, phi: float, prev_target: tuple[float, float],
                  neighbours: Sequence[tuple[float, float]],
                  excluded: npt.NDArray[np.bool_] | None = None) -> int:
    """Eqs. 12–14: the flat index of the next target cell.

    The candidate set comes first (it depends on distances only), and the benefit is
    computed on its cells alone: in a swarm of N a UAV's candidates are about 1/N of
    the grid."""
    ws = _workspace(grid.size)
    d2, cand = ws.d2, ws.cand
    _d2_into(d2, ws.a, grid, px, py)
    rs2 = params.Rs * params.Rs
    np.greater(d2, rs2, out=cand)
    if excluded is not None:
        np.logical_and(cand, ~excluded, out=cand)
    if neighbours:
        # every neighbour's test is the same float arithmetic per cell as on the whole
        # grid, so the same set; only the cells tested change: the nearest neighbour
        # (which removes the most) on the whole grid, the next ones on the cells still
        # candidates, and once those are few, all the rest at once
        near = sorted(neighbours, key=lambda q: (q[0] - px) ** 2 + (q[1] - py) ** 2)
        _d2_into(ws.a, ws.b, grid, *near[0])  # squared distance to the nearest neighbour
        np.greater_equal(ws.a, d2, out=ws.tmpb)
        np.logical_and(cand, ws.tmpb, out=ws.tmpb)
        idx = np.flatnonzero(ws.tmpb)
        rest = near[1:]
        while rest and idx.size:
            if len(rest) * idx.size > _BLOCK:
                qx, qy = rest.pop(0)
                ex = grid.cx[idx] - qx
                ey = grid.cy[idx] - qy
            else:
                q = np.array(rest)
                rest = []
                ex = grid.cx[idx] - q[:, :1]
                ey = grid.cy[idx] - q[:, 1:]
            ex *= ex
            ey *= ey
            ex += ey
            keep = ex >= d2[idx]
            idx = idx[keep if keep.ndim == 1 else keep.all(axis=0)]
    else:
        idx = np.flatnonzero(cand)
    if not idx.size:
        idx = np.flatnonzero(cand)  # nobody's cell: every cell beyond Rs (and not excluded)
        if not idx.size:
            idx = np.arange(grid.size) if excluded is None else np.flatnonzero(~excluded)
            if not idx.size:
                idx = np.arange(grid.size)
    sx, sy = prev_target
    if 4 * idx.size > grid.size:  # many candidates: whole arrays beat gathering them
        lam = _benefit_of(params, grid.cx, grid.cy, stamps, d2, tick, sx, sy)[idx]
    else:
        lam = _benefit_of(params, grid.cx[idx], grid.cy[idx], stamps[idx], d2[idx], tick, sx, sy)
    ties = idx[lam == lam.max()]  # ascending, as idx is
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
