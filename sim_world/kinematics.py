"""Vectorised unicycle kinematics (eq. 1, with the printed x→y misprint corrected)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["step_unicycle", "wrap_angle"]

F = npt.NDArray[np.float64]


def wrap_angle(phi: F) -> F:
    """Map angles to [−π, π)."""
    return np.asarray((phi + math.pi) % (2.0 * math.pi) - math.pi)


def step_unicycle(x: F, y: F, phi: F, w: F, v: float, T: float, w_max: float,
                  moving: npt.NDArray[np.bool_] | None = None) -> tuple[F, F, F]:
    """One step of eq. 1 for every UAV: the position uses the heading at t.

    ``w`` is clamped to ±w_max (the world enforces the bound whatever an agent
    sends). UAVs with ``moving`` false keep their pose."""
    wc = np.clip(w, -w_max, w_max)
    nx = x + v * T * np.cos(phi)
    ny = y + v * T * np.sin(phi)
    nphi = wrap_angle(phi + T * wc)
    if moving is not None:
        nx = np.where(moving, nx, x)
        ny = np.where(moving, ny, y)
        nphi = np.where(moving, nphi, phi)
    return nx, ny, nphi
