"""Map convergence under loss, then after loss stops (delta + keyframe/resync design).

Five UAVs all within radio range of each other (one hop), radio loss p for the first
30 s, then none. Each tick we compute the *lag*: the smallest b such that every agent's
map dominates the union of all agents' maps b ticks earlier (cell-wise ≥). The design
bound without loss is D + 3 ticks (D = hops, here 1). Reported: the lag's mean and max
while lossy, and the number of ticks after the loss stops until the lag is within the
bound for good. Run on the in-process engine: it drives the very AgentCore and radio
medium the processes use.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from antiflock_agents.mission import Event, MissionSpec, RadioConfig
from antiflock_agents.params import Params
from bench._common import machine, table
from sim_world.engine import InprocEngine

STOP_S, END_S, BOUND = 30.0, 45.0, 4


def run(loss: float, seed: int) -> tuple[float, int, int | None]:
    p = Params(area_w=800, area_h=800, layer=100, Rc=3000)
    spec = MissionSpec(params=p, uavs=5, seed=seed, duration_s=END_S, stop_coverage=None,
                       radio=RadioConfig(loss=loss), events=(Event(STOP_S, "radio", radio={"loss": 0.0}),))
    history: list[np.ndarray] = []
    lags: list[int] = []
    eng = InprocEngine(spec)

    def on_tick(_m: object) -> None:
        maps = np.stack([a.map.stamps for a in eng.agents.values()])
        history.append(maps.max(axis=0))
        lag = 0
        while lag < len(history) - 1 and not (maps >= history[-1 - lag]).all():
            lag += 1
        lags.append(lag)

    eng.progress = on_tick
    eng.run()
    stop_tick = round(STOP_S / p.T)
    lossy = lags[20:stop_tick]
    after = lags[stop_tick:]
    settle = next((i for i in range(len(after)) if all(v <= BOUND for v in after[i:])), None)
    return float(np.mean(lossy)), max(lossy), settle


def main() -> None:
    rows = []
    for loss in (0.1, 0.3, 0.5, 0.7, 0.9):
        res = [run(loss, s) for s in (1, 2, 3)]
        settle = [r[2] for r in res]
        rows.append([f"{loss:.0%}", f"{np.mean([r[0] for r in res]):.1f}", max(r[1] for r in res),
                     ", ".join("never" if s is None else str(s) for s in settle)])
    print(f"# map convergence, 5 UAVs one hop apart, bound D + 3 = {BOUND} ticks — {machine()}")
    print(table(["loss", "lag while lossy, mean (ticks)", "lag while lossy, max",
                 "ticks to settle after loss stops (3 seeds)"], rows))


if __name__ == "__main__":
    main()
