"""Swarm size against cost: the single-process engine beside a plain vectorised numpy
implementation of the same equations (bench/numpy_reference.py), N = 5 … 200.

Both fly the paper's area from the same initial poses for the same number of ticks
(the engine with its recording, radio and per-UAV maps; the reference with full-map
merges and nothing else). Printed: ticks per second of each, their ratio, and the cost
per UAV-tick; ``--plot FILE`` draws the cost per UAV-tick against N.

    python bench/bench_scale.py [--sizes 5,20,50,100,200] [--ticks 600,200,100,60,40] [--repeat 1]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from antiflock_agents.mission import MissionSpec
from bench._common import machine, table
from bench.numpy_reference import NumpySwarm
from sim_world.engine import InprocEngine
from sim_world.initial import initial_poses

TICKS = {5: 1000, 20: 300, 50: 120, 100: 60, 200: 40}


def engine_rate(n: int, ticks: int) -> float:
    spec = MissionSpec(uavs=n, seed=1, duration_s=(ticks - 1) * 0.2, stop_coverage=None)
    eng = InprocEngine(spec)
    t0 = time.perf_counter()
    r = eng.run()
    return float(r.summary["ticks"]) / (time.perf_counter() - t0)


def reference_rate(n: int, ticks: int) -> float:
    spec = MissionSpec(uavs=n, seed=1)
    sw = NumpySwarm(spec.params, initial_poses(spec.params, n, 1))
    t0 = time.perf_counter()
    for _ in range(ticks):
        sw.step()
    return ticks / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5,20,50,100,200")
    ap.add_argument("--ticks", default="", help="ticks per size (default: 1000,300,120,60,40 for 5…200)")
    ap.add_argument("--repeat", type=int, default=1, help="best of this many trials of each")
    ap.add_argument("--plot", help="write the cost per UAV-tick against N to this PNG")
    a = ap.parse_args()
    sizes = [int(s) for s in a.sizes.split(",")]
    ticks = [int(t) for t in a.ticks.split(",")] if a.ticks else [TICKS.get(n, 40) for n in sizes]
    rows, costs = [], []
    for n, t in zip(sizes, ticks, strict=True):
        eng = max(engine_rate(n, t) for _ in range(a.repeat))
        ref = max(reference_rate(n, t) for _ in range(a.repeat))
        us_e, us_r = 1e6 / eng / n, 1e6 / ref / n
        costs.append((n, us_e, us_r))
        rows.append([n, t, f"{eng:.1f}", f"{ref:.1f}", f"{eng / ref:.2f}", f"{us_e:.0f}", f"{us_r:.0f}"])
        print(f"N={n}: engine {eng:.1f} ticks/s, numpy reference {ref:.1f} ticks/s", file=sys.stderr, flush=True)
    print(f"# single-process engine against the numpy reference (best of {a.repeat}) — {machine()}")
    print(table(["N", "ticks", "engine ticks/s", "reference ticks/s", "ratio", "engine µs/UAV-tick",
                 "reference µs/UAV-tick"], rows))
    base = costs[0][1]
    print("engine cost per UAV-tick against N = " + str(costs[0][0]) + ": "
          + ", ".join(f"{c / base:.2f}× at {n}" for n, c, _ in costs))
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot([c[0] for c in costs], [c[1] for c in costs], "o-", label="antiflock, single process")
        ax.plot([c[0] for c in costs], [c[2] for c in costs], "s--", label="numpy reference")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("UAVs (N)")
        ax.set_ylabel("µs per UAV-tick")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)


if __name__ == "__main__":
    main()
