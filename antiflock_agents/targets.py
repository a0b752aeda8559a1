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


def benefit(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
            px: float, py: float, sx: float, sy: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Eq. 12 for every cell; returns (λ, squared distance to the UAV)."""
    dx = grid.cx - px
    dy = grid.cy - py
    d2 = dx * dx + dy * dy
    ds = np.hypot(grid.cx - sx, grid.cy - sy)
    bracket = params.rho + (1.0 - params.rho) * np.exp(-params.alpha * np.sqrt(d2) - params.beta * ds)
    # a stamp is k+1 for a visit at tick k, 0 for never: t − I^p = (k + 1 − stamp)·T
    age = ((tick + 1.0) - stamps) * params.T
    return age * bracket, d2


def select_target(params: Params, grid: Grid, stamps: npt.NDArray[np.uint32], tick: int,
                  px: float, py: float, phi: float, prev_target: tuple[float, float],
                  neighbours: Sequence[tuple[float, float]],
                  excluded: npt.NDArray[np.bool_] | None = None) -> int:
    """Eqs. 12–14: the flat index of the next target cell."""
    lam, d2 = benefit(params, grid, stamps, tick, px, py, prev_target[0], prev_target[1])
    beyond = d2 > params.Rs * params.Rs
    cand = beyond.copy()
    for qx, qy in neighbours:
        ex = grid.cx - qx
        ey = grid.cy - qy
        cand &= (ex * ex + ey * ey) >= d2
    if excluded is not None:
        cand &= ~excluded
        beyond &= ~excluded
    if not cand.any():
        cand = beyond if beyond.any() else (np.ones_like(beyond) if excluded is None else ~excluded)
        if not cand.any():
            cand = np.ones_like(beyond)
    masked = np.where(cand, lam, -np.inf)
    best = masked.max()
    ties = np.flatnonzero(masked == best)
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
