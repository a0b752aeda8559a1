"""One agent's decision time per tick on 80×80, 200×200 and 400×400 grids, faithful and
with the safe option (``--set safe=true``: the escape-circle filter on top).

``step`` is the whole AgentCore.step (merge two neighbours' beacons, mark, choose a
target, control law, compose the broadcast); ``decide`` is the policy alone."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from antiflock_agents.api import Observation
from antiflock_agents.core import AgentCore, Pose
from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params
from bench._common import machine, table


def run(cell: float, ticks: int = 300, safe: bool = False) -> tuple[int, float, float, float]:
    p = Params(cell=cell, safe=safe)
    g = Grid.from_params(p)
    me, n1, n2 = (AgentCore(i, p, g, []) for i in range(3))
    rng = np.random.default_rng(0)
    # warm the maps with a history so the benefit has structure
    for k in range(200):
        for a in (me, n1, n2):
            a.map.mark(g.disk_indices(*rng.uniform(0, 2000, 2), p.Rs), k + 1)
    step_t, dec_t = [], []
    inbox: list = []
    for k in range(200, 200 + ticks):
        pose = Pose(1000.0 + 3 * (k - 200), 1000.0, 0.0)
        _, b1 = n1.step(k, Pose(1200.0, 1100.0 + (k - 200), 1.0))
        _, b2 = n2.step(k, Pose(800.0, 900.0, 2.0))
        t0 = time.perf_counter()
        me.step(k, pose, inbox)
        step_t.append(time.perf_counter() - t0)
        obs = Observation(k, k * p.T, pose.x, pose.y, pose.phi, me.neighbours(k), me.map.stamps)
        t0 = time.perf_counter()
        me.policy.decide(obs)
        dec_t.append(time.perf_counter() - t0)
        inbox = [b1, b2]
    step_t.sort()
    return g.nx, statistics.median(step_t) * 1e3, step_t[int(0.99 * len(step_t))] * 1e3, statistics.median(dec_t) * 1e3


def main() -> None:
    rows = []
    for cell in (25.0, 10.0, 5.0):
        for safe in (False, True):
            nx, med, p99, dec = run(cell, safe=safe)
            rows.append([f"{nx}×{nx}", "safe" if safe else "faithful", f"{med:.3f}", f"{p99:.3f}", f"{dec:.3f}"])
    print(f"# agent decision time per tick, 2 neighbours — {machine()}")
    print(table(["grid", "policy", "step median (ms)", "step p99 (ms)", "decide median (ms)"], rows))


if __name__ == "__main__":
    main()
