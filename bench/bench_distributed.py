"""Distributed lockstep against the single-process engine, on the same scenario.

For N = 5, 10, 20, 50 agent processes (plus world and router) on this machine: ticks
per second of the distributed lockstep run and of the in-process engine, their ratio,
and where a tick's wall time goes: the world's own work, the agents' decision step
(mean per agent), and the rest of the world's wait (transport, scheduling, wake-ups).
Also: radio bytes per UAV per second with deltas against sending full maps. "steal %"
is the share of the vCPUs' time the hypervisor gave to other guests during each
distributed run (from /proc/stat): on a shared VM it explains most of the spread.

``--layouts fixed,random`` measures every N twice: with the children's address-space
layout randomised (the default) and fixed (``--fixed-layout``, the benchmarking switch
``deploy.procs.fixed_layout``), trials of the two interleaved.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from antiflock_agents.mission import MissionSpec
from bench._common import machine, table
from deploy.launcher import run_distributed
from sim_world.engine import InprocEngine


def _cpu_times() -> list[int]:
    """The machine's aggregate CPU times from /proc/stat (user … steal), in clock ticks."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return [0] * 8


def _steal_pct(before: list[int], after: list[int]) -> float:
    """Share of the vCPUs' time the hypervisor gave to someone else (steal) in between."""
    d = [a - b for a, b in zip(after, before, strict=True)]
    return 100.0 * d[7] / max(sum(d), 1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="5,10,20,50")
    ap.add_argument("--seconds", type=float, default=None,
                    help="simulated seconds per run, no coverage stop (default: the default mission, "
                         "paper scenario until 99 %% coverage, as `antiflock run --seed 1 --uavs N`)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="alternate the two engines this many times per N and report the median ratio "
                         "(this shared VM's speed drifts by ±30 %% within minutes)")
    ap.add_argument("--layouts", default="random",
                    help="random (the default: address-space randomisation on), fixed (the benchmarking "
                         "switch --fixed-layout), or both (random,fixed)")
    args = ap.parse_args()
    layouts = args.layouts.split(",")
    rows: list[list[object]] = []
    brk: list[list[object]] = []
    cpus: list[list[object]] = []
    for n in [int(v) for v in args.sizes.split(",")]:
        spec = (MissionSpec(uavs=n, seed=1) if args.seconds is None
                else MissionSpec(uavs=n, seed=1, duration_s=args.seconds, stop_coverage=None))
        per_layout: dict[str, list[tuple[float, float, dict, dict]]] = {lay: [] for lay in layouts}
        for _ in range(max(1, args.repeat)):
            for layout in layouts:
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.perf_counter()
                    inproc = InprocEngine(spec, out=Path(tmp) / "inproc").run().summary
                    inproc_tps = inproc["ticks"] / (time.perf_counter() - t0)
                    c0 = _cpu_times()
                    s = run_distributed(spec, Path(tmp) / "zenoh", fixed_layout=layout == "fixed")
                    s["steal_pct"] = _steal_pct(c0, _cpu_times())
                per_layout[layout].append((s["ticks"] / s["wall_s"] / inproc_tps, inproc_tps, inproc, s))
        medians = {}
        for layout in layouts:
            trials = sorted(per_layout[layout], key=lambda t: t[0])
            medians[layout] = ratio, inproc_tps, _, s = trials[len(trials) // 2]  # the median trial
            rows.append([n, layout, s["ticks"], f"{inproc_tps:.0f}", f"{s['ticks'] / s['wall_s']:.0f}",
                         f"{ratio:.2f}", " ".join(f"{t[0]:.2f}" for t in trials),
                         " ".join(f"{t[3]['steal_pct']:.0f}" for t in trials)])
        ratio, inproc_tps, inproc, s = medians[layouts[0]]  # the other tables: the first layout
        ticks, wall = s["ticks"], s["wall_s"]
        step = sum(a["step_ms_mean"] for a in s["agents"].values()) / max(len(s["agents"]), 1)
        world_ms = 1000 * (wall - s["world_wait_s"]) / ticks
        wait_ms = 1000 * s["world_wait_s"] / ticks
        full_map_bps = 4 * spec.params.nx * spec.params.ny / spec.params.T
        cpu = s["cpu_s"]
        cpus.append([n, f"{inproc['wall_s']:.2f}", cpu["world"], cpu["router"], cpu["agents_total"],
                     f"{cpu['world'] + cpu['router'] + cpu['agents_total']:.2f}", f"{wall:.2f}"])
        brk.append([n, f"{1000 * wall / ticks:.2f}", f"{world_ms:.2f}", f"{wait_ms:.2f}", f"{step:.3f}",
                    f"{s['bytes_per_uav_s']:.0f}", f"{full_map_bps:.0f}",
                    f"{100 * s['bytes_per_uav_s'] / full_map_bps:.2f}%"])
    what = "the default mission (to 99 % coverage)" if args.seconds is None else f"{args.seconds:g} s simulated"
    print(f"# distributed lockstep vs in-process (both recording), {what}, "
          f"median of {args.repeat} alternating trials — {machine()}")
    print(table(["N", "layout", "ticks", "inproc ticks/s", "zenoh ticks/s", "ratio (median)", "all ratios",
                 "steal % (zenoh runs)"], rows))
    print()
    print(f"# where a distributed tick goes (ms per tick) and radio bytes; layout {layouts[0]}")
    print(table(["N", "tick", "world work", "world waits", "agent step (mean)", "radio B/UAV/s",
                 "full maps B/UAV/s", "delta/full"], brk))
    print()
    print("# CPU seconds per process role (start-up included) against the in-process run's wall time")
    print(table(["N", "inproc wall s", "world cpu s", "router cpu s", "agents cpu s", "total cpu s",
                 "zenoh wall s"], cpus))


if __name__ == "__main__":
    main()

