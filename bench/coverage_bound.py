"""A lower bound of t99 that knows where the UAVs start, beside LB = L·W / (N · 2 Rs · v).

LB assumes every UAV sweeps new ground from the first tick, wherever it starts. This bound
also uses the starting poses of a seed (``sim_world.initial``): by time t a UAV can have
sensed only cells whose centres lie within v·t + Rs of where it started, and at most as
many cells as a disc of radius r = Rs + cell·√2/2 sweeps along a path of v·t (area
π r² + 2 r v t: the cell squares whose centres the sensor's disc reaches lie in the disc
grown by half a cell's diagonal). For 99 % coverage every rectangle R of the area may keep
at most 1 % of the area's cells unsensed, so Σ_i min(that many cells, R's cells within
reach of UAV i) must reach |R| − 1 %. The figure is, over rectangles on a 100 m lattice,
the largest t (in steps of 0.01 LB) at which that still fails for some rectangle. Turning,
the lanes and the radio are ignored, so any policy's t99 is above it; how far above says
how much is left to gain. (LB itself is not a bound on t99: it leaves out the 1 % and the
area sensed at the first tick.)

    python bench/coverage_bound.py [--uavs 5,10,20] [--seeds 10]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params
from bench._common import machine, table
from deploy.policy_study import lower_bound
from sim_world.initial import initial_poses


def position_bound(p: Params, n: int, seed: int, step_cells: int = 4, limit: float = 10.0) -> float:
    """The bound for ``seed``'s starting poses, in units of LB (``limit`` if it still fails
    there: the bound is then at least that)."""
    g = Grid.from_params(p)
    cx, cy = g.cx.reshape(g.ny, g.nx), g.cy.reshape(g.ny, g.nx)
    poses = initial_poses(p, n, seed)
    lb = lower_bound(p, n)
    xe = np.unique(np.append(np.arange(0, g.nx, step_cells), g.nx))
    ye = np.unique(np.append(np.arange(0, g.ny, step_cells), g.ny))
    xa, xb = np.meshgrid(xe, xe, indexing="ij")
    ya, yb = np.meshgrid(ye, ye, indexing="ij")
    xs = np.stack([xa[xa < xb], xb[xa < xb]], 1)
    ys = np.stack([ya[ya < yb], yb[ya < yb]], 1)
    rx = np.repeat(xs, len(ys), axis=0)
    ry = np.tile(ys, (len(xs), 1))
    need = (rx[:, 1] - rx[:, 0]) * (ry[:, 1] - ry[:, 0]) - 0.01 * g.size
    done = np.zeros(len(rx), dtype=bool)  # rectangles that could be covered by now
    r = p.Rs + g.cell * np.sqrt(0.5)
    failed = 0.0  # the last step at which some rectangle could not yet be covered
    for f in np.arange(0.01, limit, 0.01):
        t = f * lb
        cap = (np.pi * r ** 2 + 2.0 * r * p.v * t) / g.cell ** 2
        total = np.zeros(len(rx))
        for x, y, _ in poses:
            reach = ((cx - x) ** 2 + (cy - y) ** 2 <= (p.v * t + p.Rs) ** 2).astype(np.int64)
            s = np.zeros((g.ny + 1, g.nx + 1), dtype=np.int64)
            s[1:, 1:] = reach.cumsum(0).cumsum(1)
            cells = s[ry[:, 1], rx[:, 1]] - s[ry[:, 0], rx[:, 1]] - s[ry[:, 1], rx[:, 0]] + s[ry[:, 0], rx[:, 0]]
            total += np.minimum(cells, cap)
        done |= total >= need
        if done.all():
            return failed
        failed = float(f)
    return limit


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--uavs", default="5,10,20")
    ap.add_argument("--seeds", type=int, default=10)
    a = ap.parse_args(argv)
    p = Params()
    print(machine())
    rows = []
    for n in (int(v) for v in a.uavs.split(",")):
        b = [position_bound(p, n, s) for s in range(1, a.seeds + 1)]
        rows.append([str(n), f"{lower_bound(p, n):.1f}", f"{np.mean(b):.2f}", f"{min(b):.2f}", f"{max(b):.2f}"])
    print(table(["N", "LB (s)", f"bound / LB, mean of seeds 1…{a.seeds}", "min", "max"], rows))


if __name__ == "__main__":
    main()
