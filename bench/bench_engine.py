"""Single-process engine throughput: ticks (steps) per second at N = 5, 20, 50."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from antiflock_agents.mission import MissionSpec
from bench._common import machine, table
from sim_world.engine import InprocEngine


def main() -> None:
    rows = []
    for n, ticks in ((5, 2000), (20, 600), (50, 250)):
        spec = MissionSpec(uavs=n, seed=1, duration_s=ticks * 0.2, stop_coverage=None)
        best = 0.0
        for _ in range(3):
            eng = InprocEngine(spec)
            t0 = time.perf_counter()
            r = eng.run()
            dt = time.perf_counter() - t0
            best = max(best, r.summary["ticks"] / dt)
        rows.append([n, r.summary["ticks"], f"{best:.0f}", f"{1e3 / best:.2f}", f"{1e6 / best / n:.0f}"])
    print(f"# engine steps per second (best of 3) — {machine()}")
    print(table(["N", "ticks", "steps/s", "ms/step", "µs/UAV-step"], rows))


if __name__ == "__main__":
    main()
