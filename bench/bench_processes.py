"""Start-up and memory of a distributed run: `antiflock run` with N agent processes.

Printed: seconds from launch to the announced router, to the first tick (the first swarm
telemetry on the bus), and to the end; proportional set size (PSS, from
/proc/PID/smaps_rollup: shared pages split among the processes that share them) of the
world, the router and the agents, sampled every ``--every`` seconds; and the world's PSS
over the run (first sample, largest, last), to see whether it stays flat.

    python bench/bench_processes.py --uavs 100 --seconds 20
    python bench/bench_processes.py --uavs 20 --seconds 3600 --clock realtime --every 60
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh

from antiflock_agents.bus import zenoh_config
from antiflock_agents.keys import RunKeys
from bench._common import machine, table


def _pss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def _title(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def _roles(run_id: str, endpoint: str) -> dict[str, list[int]]:
    """The run's processes by the titles they give themselves (docs/deploy.md): its run id,
    or (the router) its endpoint."""
    out: dict[str, list[int]] = {"world": [], "router": [], "agent": []}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        t = _title(int(name))
        if not t.startswith("antiflock ") or (run_id not in t and endpoint not in t):
            continue
        role = t.split()[1]
        if role in out:
            out[role].append(int(name))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--every", type=float, default=5.0, help="seconds between memory samples")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        argv = [sys.executable, "-m", "deploy.cli", "run", "--uavs", str(a.uavs), "--seed", "1", "--duration",
                str(a.seconds), "--target", "0", "--clock", a.clock, "--out", f"{tmp}/run", "--quiet", "--no-plots"]
        t0 = time.monotonic()
        proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        first_tick = threading.Event()
        t_first = [0.0]
        try:
            assert proc.stderr is not None
            run_id = endpoint = ""
            while not run_id:
                ready, _, _ = select.select([proc.stderr], [], [], 120)
                line = proc.stderr.readline() if ready else ""
                if not line:
                    raise SystemExit("the launcher did not announce its run")
                if line.startswith("antiflock: run id "):
                    parts = line.split()
                    run_id, endpoint = parts[3].rstrip(","), parts[5]
            t_announced = time.monotonic() - t0
            session = zenoh.open(zenoh_config(connect=[endpoint]))

            def on_swarm(_s: zenoh.Sample) -> None:
                if not first_tick.is_set():
                    t_first[0] = time.monotonic() - t0
                    first_tick.set()

            sub = session.declare_subscriber(RunKeys(run_id).telemetry_swarm, on_swarm)
            threading.Thread(target=lambda: [proc.stderr.read()], daemon=True).start()  # type: ignore[union-attr]
            samples: list[tuple[float, dict[str, list[int]]]] = []
            while proc.poll() is None:
                if first_tick.wait(0) or not samples:
                    roles = _roles(run_id, endpoint)
                    pss = {r: [v for v in (_pss_kib(p) for p in pids) if v is not None] for r, pids in roles.items()}
                    if first_tick.is_set():
                        samples.append((time.monotonic() - t0, pss))
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(a.every)
            t_end = time.monotonic() - t0
            sub.undeclare()
            session.close()
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    if not samples:
        raise SystemExit("no memory sample was taken after the first tick")
    full = [p for _, p in samples if len(p["agent"]) == max(len(q["agent"]) for _, q in samples)]
    steady = full[len(full) // 2]  # mid-run, every agent up
    mib = lambda kib: f"{kib / 1024:.1f}"  # noqa: E731
    print(f"# {a.uavs} agent processes, {a.clock}, {a.seconds:g} s simulated — {machine()}")
    print(table(["launch → router s", "launch → first tick s", "launch → end s", "samples"],
                [[f"{t_announced:.1f}", f"{t_first[0]:.1f}", f"{t_end:.1f}", len(samples)]]))
    ag = steady["agent"]
    print(table(["world PSS MiB", "router PSS MiB", "agents", "agent PSS MiB mean", "agent PSS MiB max",
                 "all PSS MiB"],
                [[mib(sum(steady["world"])), mib(sum(steady["router"])), len(ag),
                  mib(statistics.mean(ag)) if ag else "—", mib(max(ag)) if ag else "—",
                  mib(sum(sum(v) for v in steady.values()))]]))
    world = [(t, sum(p["world"])) for t, p in samples if p["world"]]
    if world:
        print(table(["world PSS MiB: first (s)", "largest", "last (s)"],
                    [[f"{mib(world[0][1])} ({world[0][0]:.0f})", mib(max(w for _, w in world)),
                      f"{mib(world[-1][1])} ({world[-1][0]:.0f})"]]))


if __name__ == "__main__":
    main()
