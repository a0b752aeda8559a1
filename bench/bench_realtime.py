"""Realtime tick pacing: 20 agents at 1× — tick start jitter against the wall clock,
how many agent answers missed their tick, and how old the neighbours an agent decided with
were (a beacon's radio delay, in ticks, shows in it: one tick by default)."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from antiflock_agents.mission import MissionSpec
from bench._common import machine, table
from deploy.launcher import run_distributed


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--uavs", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--speed", type=float, default=1.0)
    a = ap.parse_args()
    spec = MissionSpec(uavs=a.uavs, seed=1, duration_s=a.seconds, stop_coverage=None)
    with tempfile.TemporaryDirectory() as tmp:
        s = run_distributed(spec, Path(tmp) / "rt", clock="realtime", speed=a.speed)
    period_ms = 1000 * spec.params.T / a.speed
    misses = sum(s["deadline_misses"].values())
    answers = s["ticks"] * a.uavs
    print(f"# realtime {a.speed:g}×, {a.uavs} agents, {a.seconds:g} s simulated — {machine()}")
    print(table(["agents", "ticks", "period ms", "wall s", "jitter p50 ms", "jitter p99 ms", "missed answers",
                 "late commands", "neighbour age ticks mean / p99"],
                [[a.uavs, s["ticks"], f"{period_ms:.0f}", f"{s['wall_s']:.1f}", s["tick_jitter_ms_p50"],
                  s["tick_jitter_ms_p99"], f"{misses} / {answers}", s["late_commands"],
                  f"{s['neighbour_age_ticks_mean']:.2f} / {s['neighbour_age_ticks_p99']}"]]))


if __name__ == "__main__":
    main()
