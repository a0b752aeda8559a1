"""Seeded initial poses: uniform in the area, outside obstacles, at least d_o apart, uniform
heading. With the safe policy a pose must also have a clear escape circle, and the escape
circles the UAVs commit to (``initial_side``) must be ``separation + 2δ`` apart pairwise:
the safety invariants must hold once to be kept, and the first decision is taken before
anything has been heard (docs/safety.md)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from antiflock_agents.geometry import Obstacle
from antiflock_agents.params import Params
from antiflock_agents.safety import circle_centre, circle_margin, drift_bound, escape_radius, initial_side

__all__ = ["initial_poses", "world_rng"]


def world_rng(seed: int, stream: int = 0) -> np.random.Generator:
    """The world's random streams (``stream`` 0: initial poses, 1: radio, …)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(0, stream)))


def initial_poses(params: Params, n: int, seed: int, obstacles: Sequence[Obstacle] = (), *,
                  max_tries: int = 100_000) -> np.ndarray:
    """An ``(n, 3)`` array of ``(x, y, φ)``, drawn by rejection sampling."""
    rng = world_rng(seed, 0)
    out = np.empty((n, 3))
    circles: list[tuple[float, float]] = []
    rho = escape_radius(params)
    apart = 2.0 * rho + params.separation + 2.0 * drift_bound(params)
    k = tries = 0
    while k < n:
        tries += 1
        if tries > max_tries:
            extra = " with clear escape circles kept apart (safe policy)" if params.safe else ""
            raise ValueError(f"cannot place {n} UAVs at least d_o={params.d_o:g} m apart{extra}")
        x, y = rng.uniform(0.0, params.area_w), rng.uniform(0.0, params.area_h)
        if k and np.min(np.hypot(out[:k, 0] - x, out[:k, 1] - y)) < params.d_o:
            continue
        if any(ob.contains(x, y) for ob in obstacles):
            continue
        phi = rng.uniform(-np.pi, np.pi)  # drawn here, as always: the same seeds give the same starts
        if params.safe:
            side = initial_side(params, obstacles, x, y, phi)
            cx, cy = circle_centre(params, x, y, phi, side)
            if circle_margin(params, obstacles, cx, cy, rho) < 0:
                continue
            if any(np.hypot(cx - ox, cy - oy) < apart for ox, oy in circles):
                continue
            circles.append((cx, cy))
        out[k] = (x, y, phi)
        k += 1
    return out
