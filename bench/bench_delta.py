"""Radio bytes of the delta encoding against a full map, over a paper run (5 UAVs)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from antiflock_agents.coverage import encode_delta
from antiflock_agents.mission import MissionSpec
from bench._common import machine, table
from sim_world.engine import InprocEngine


def main() -> None:
    rows = []
    for seed in (1, 2, 3):
        r = InprocEngine(MissionSpec(seed=seed)).run()
        s = r.summary
        ticks = s["ticks"]
        p = MissionSpec().params
        raw_full = 4 * p.nx * p.ny  # a full map of uint32 stamps
        enc_full = max(len(encode_delta(a.map.full(), p.nx, p.ny)) for a in r.agents.values())
        per_tick = sum(a.stats.bytes_sent for a in r.agents.values()) / (5 * ticks)
        keyframes = s["keyframes_sent"]
        rows.append([seed, ticks, f"{per_tick:.1f}", raw_full, enc_full, f"{100 * per_tick / raw_full:.2f}%",
                     keyframes, f"{s['bytes_per_uav_s']:.0f}"])
    print(f"# delta bytes per UAV per tick over a paper run (to 99%) — {machine()}")
    print(table(["seed", "ticks", "delta B/UAV/tick", "full map B (raw)", "full map B (encoded, end)",
                 "delta / raw full", "keyframes", "radio B/UAV/s incl. header"], rows))


if __name__ == "__main__":
    main()
