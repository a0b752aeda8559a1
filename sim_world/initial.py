"""Seeded initial poses: uniform in the area, at least d_o apart, uniform heading."""

from __future__ import annotations

import numpy as np

from antiflock_agents.params import Params

__all__ = ["initial_poses", "world_rng"]


def world_rng(seed: int, stream: int = 0) -> np.random.Generator:
    """The world's random streams (``stream`` 0: initial poses, 1: radio, …)."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(0, stream)))


def initial_poses(params: Params, n: int, seed: int, *, max_tries: int = 100_000) -> np.ndarray:
    """An ``(n, 3)`` array of ``(x, y, φ)``, drawn by rejection sampling."""
    rng = world_rng(seed, 0)
    out = np.empty((n, 3))
    k = tries = 0
    while k < n:
        tries += 1
        if tries > max_tries:
            raise ValueError(f"cannot place {n} UAVs at least d_o={params.d_o:g} m apart")
        x, y = rng.uniform(0.0, params.area_w), rng.uniform(0.0, params.area_h)
        if k and np.min(np.hypot(out[:k, 0] - x, out[:k, 1] - y)) < params.d_o:
            continue
        out[k] = (x, y, rng.uniform(-np.pi, np.pi))
        k += 1
    return out
