"""``antiflock nemesis``: a seeded schedule of faults over a long lockstep run of real
processes, and the invariants checked after it (in the manner of Jepsen's nemesis).

The schedule (:func:`make_schedule`, pure: the same seed gives the same schedule) splits
the mission into slots of equal length and puts one fault in each, the first five slots
one of each kind in a seeded order, the rest drawn at random:

- ``kill``: SIGKILL of an agent process (a scenario event, carried out by the launcher's
  supervisor), and a restart of that UAV later in the slot (an empty map);
- ``freeze``: SIGSTOP of an agent process, SIGCONT later in the slot;
- ``partition``: the radio splits the swarm into two groups, healed later in the slot;
- ``router``: SIGKILL of the Zenoh router, restarted on the same endpoint after a seeded
  outage (done by this command, at the tick it is due);
- ``world``: SIGKILL of the world (its launcher then stops the rest), followed by
  ``antiflock run --resume`` from its last checkpoint.

The first three are scenario events, so the single-process engine flies them too; the
last two are faults of the infrastructure, which a lockstep run must not notice. So the
invariants (:func:`check`) are exact:

- the run ended by its own end condition, complete, every tick recorded once;
- its trajectory and metrics are byte-identical to the single-process engine's for the
  same scenario (nothing lost, nothing changed: the run is reproducible);
- every kill, freeze, restart and partition was seen at the tick it was done (within one);
- the world reported each router outage (``router_lost``, then ``router_back``);
- restarted UAVs recovered their maps, and maps reconverged after each heal, within the
  documented bounds (docs/reliability.md);
- no process logged a traceback, and none is left behind.

The report goes to ``nemesis.json`` in the run directory and, in short, to stderr.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.bus import BoundedQueue, Received, ZenohBus, zenoh_config
from antiflock_agents.errors import ConfigError, ProtocolError, RunError
from antiflock_agents.keys import RunKeys
from antiflock_agents.wire import MAX_TICK, decode_json

from .procs import Child, ProcessGroup, free_port, live_processes, python_cmd

__all__ = ["KINDS", "Fault", "check", "make_schedule", "run_nemesis", "scenario_toml"]

KINDS = ("kill", "freeze", "partition", "router", "world")
MIN_SLOT_S = 30.0  # a slot holds a checkpoint (every 100 ticks of 0.2 s) before its world kill
T = 0.2  # the paper's tick, which the nemesis scenario keeps
RESTART_RECOVERY_BOUND = 5  # ticks: a restarted UAV knows as much as its neighbours (less a disk)
RECONVERGE_BOUND = 4  # ticks: D + 3 with every UAV in radio range of every other (D = 1)


@dataclass(frozen=True, slots=True)
class Fault:
    kind: str
    at: float  # simulated seconds
    until: float | None = None  # kill: restart; freeze: thaw; partition: heal (simulated s)
    uav: int | None = None
    groups: tuple[tuple[int, ...], ...] = ()
    outage_s: float = 0.0  # router: wall seconds it stays dead

    @property
    def tick(self) -> int:
        return round(self.at / T)


def make_schedule(seed: int, duration_s: float, uavs: int, faults: int) -> list[Fault]:
    """A seeded schedule of ``faults`` faults over a mission of ``duration_s``."""
    if faults < 1:
        raise ConfigError("--faults", f"must be ≥ 1, got {faults}")
    if uavs < 2:
        raise ConfigError("--uavs", f"must be ≥ 2 (a partition needs two groups), got {uavs}")
    slot = duration_s / (faults + 1)  # the last slot stays quiet: the run ends after every heal
    if slot < MIN_SLOT_S:
        raise ConfigError("--faults", f"{faults} faults need a mission of at least {(faults + 1) * MIN_SLOT_S:g} s "
                                      f"(one per {MIN_SLOT_S:g} s, and a quiet end), got {duration_s:g} s")
    rng = np.random.default_rng([seed, 0x6E656D])
    kinds = [KINDS[i] for i in rng.permutation(len(KINDS))][:faults]
    kinds += [KINDS[int(i)] for i in rng.integers(0, len(KINDS), faults - len(kinds))]
    out = []
    for n, kind in enumerate(kinds):
        s0 = n * slot
        at = round((s0 + 0.2 * slot) / T) * T
        if kind == "kill":
            out.append(Fault(kind, at, round((s0 + 0.5 * slot) / T) * T, int(rng.integers(uavs))))
        elif kind == "freeze":
            out.append(Fault(kind, at, round((s0 + 0.4 * slot) / T) * T, int(rng.integers(uavs))))
        elif kind == "partition":
            members = rng.permutation(uavs)
            cut = int(rng.integers(1, uavs))
            groups = (tuple(sorted(int(u) for u in members[:cut])), tuple(sorted(int(u) for u in members[cut:])))
            out.append(Fault(kind, at, round((s0 + 0.6 * slot) / T) * T, groups=groups))
        elif kind == "router":
            out.append(Fault(kind, round((s0 + 0.5 * slot) / T) * T, outage_s=round(float(rng.uniform(0.5, 2.5)), 2)))
        else:
            out.append(Fault(kind, round((s0 + 0.8 * slot) / T) * T))
    return out


def scenario_toml(seed: int, duration_s: float, uavs: int, schedule: list[Fault]) -> str:
    """The scenario file of a nemesis run: the paper's mission, every UAV in radio range of
    every other, and the schedule's faults that are scenario events."""
    lines = [f"name = \"nemesis-{seed}\"", f"seed = {seed}", "[uavs]", f"count = {uavs}", "[mission]",
             f"duration = {duration_s!r}", "stop_coverage = false", "[radio]", "range = 3000.0"]

    def event(at: float | None, kind: str, **fields: Any) -> None:
        assert at is not None
        lines.extend(["[[events]]", f"at = {at!r}", f"kind = \"{kind}\""])
        lines.extend(f"{k} = {json.dumps(v)}" for k, v in fields.items())

    for f in schedule:
        if f.kind == "kill":
            event(f.at, "kill", uav=f.uav)
            event(f.until, "restart", uav=f.uav)
        elif f.kind == "freeze":
            event(f.at, "freeze", uav=f.uav)
            event(f.until, "thaw", uav=f.uav)
        elif f.kind == "partition":
            event(f.at, "partition", groups=[list(g) for g in f.groups])
            event(f.until, "heal")
    return "\n".join(lines) + "\n"


# -- running it -----------------------------------------------------------------------------


#: the largest telemetry sample the watch reads (the swarm's, of a large swarm, included)
MAX_WATCHED_BYTES = 8 * 1024 * 1024


class _Watch:
    """The run's swarm telemetry and events, seen from a plain client of the router."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.tick = -1
        self.events: list[dict[str, Any]] = []
        self.rejected = 0  # samples on the watched keys that were not the world's telemetry
        self.q: BoundedQueue[Received] = BoundedQueue(100_000, "drop_oldest")
        self.bus: ZenohBus | None = None

    def follow(self, run_id: str) -> None:
        if self.bus is not None:
            self.bus.close()
        keys = RunKeys(run_id)
        self.swarm_key, self.events_key = keys.telemetry_swarm, keys.telemetry_events
        self.bus = ZenohBus(zenoh_config(connect=[self.endpoint]))
        self.bus.subscribe(keys.telemetry_swarm, self.q, MAX_WATCHED_BYTES)
        self.bus.subscribe(keys.telemetry_events, self.q, MAX_WATCHED_BYTES)

    async def until_tick(self, k: int, launcher: Child) -> bool:
        """Until the run reaches tick ``k``; False if the launcher ended first."""
        while self.tick < k:
            if not launcher.alive():
                return False
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.5):  # to notice a launcher that ended
                    self._take(await self.q.get())
        return True

    def _take(self, r: Received) -> None:
        """One sample of the run's telemetry; one that is not what the world publishes there
        (anybody on the router may publish on those keys) is counted and left out."""
        try:
            data = decode_json(r.payload, "telemetry", MAX_WATCHED_BYTES)
        except ProtocolError:
            data = None
        if not isinstance(data, dict):
            self.rejected += 1
        elif r.key == self.swarm_key:
            tick = data.get("tick")
            if type(tick) is int and 0 <= tick <= MAX_TICK:
                self.tick = max(self.tick, tick)
            else:
                self.rejected += 1
        elif isinstance(data.get("event"), str):
            self.events.append(data)
        else:
            self.rejected += 1

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None


async def _router(pg: ProcessGroup, ep: str, name: str) -> Child:
    r = pg.start(name, python_cmd("router", "--listen", ep), pipe_stdout=True)
    await asyncio.to_thread(r.wait_line, lambda s: s.startswith("READY"), 30)
    return r


async def run_nemesis(seed: int, duration_s: float, uavs: int, faults: int, out: Path) -> dict[str, Any]:
    """Fly the schedule; returns the report (also written to ``out/nemesis.json``)."""
    from .scenario import load_scenario

    schedule = make_schedule(seed, duration_s, uavs, faults)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    scen = out / "nemesis.toml"
    scen.write_text(scenario_toml(seed, duration_s, uavs, schedule))
    spec = load_scenario(str(scen)).spec
    t0 = time.monotonic()
    done: list[dict[str, Any]] = []
    launches = 0
    pg = ProcessGroup(out / "logs")
    watch = _Watch(ep := f"tcp/127.0.0.1:{free_port()}")
    try:
        router = await _router(pg, ep, "router")
        common = ["--connect", ep, "--quiet", "--no-plots"]

        def launch(*how: str) -> Child:
            nonlocal launches
            launches += 1
            run_id = f"nemesis-{seed}-{launches}"
            watch.follow(run_id)
            return pg.start(f"run-{launches}", python_cmd("run", *how, "--run-id", run_id, *common))

        launcher = launch(str(scen), "--out", str(run_dir))
        for f in (f for f in schedule if f.kind in ("router", "world")):
            if not await watch.until_tick(f.tick, launcher):
                break
            if f.kind == "router":
                os.kill(router.pid, signal.SIGKILL)
                await asyncio.to_thread(router.popen.wait, 30)
                await asyncio.sleep(f.outage_s)  # the fault's length
                router = await _router(pg, ep, f"router-{len(done)}")
                done.append({"kind": "router", "tick": watch.tick, "outage_s": f.outage_s})
            else:
                worlds = [pid for pid, cmd in live_processes(str(run_dir)) if cmd.startswith("antiflock world")]
                if len(worlds) != 1:
                    raise RunError(f"nemesis: expected one world process of {run_dir}, found {len(worlds)}")
                os.kill(worlds[0], signal.SIGKILL)
                rc = await asyncio.to_thread(launcher.popen.wait, 60)
                done.append({"kind": "world", "tick": watch.tick, "launcher_exit": rc})
                launcher = launch("--resume", str(run_dir))
        rc = await asyncio.to_thread(launcher.popen.wait, max(600.0, 2 * duration_s))
        await watch.until_tick(10**9, launcher)  # the events still in flight
    finally:
        watch.close()
        pg.stop_all(grace=15)  # a launcher stops its own children first
    report = check(spec, schedule, run_dir, out, watch.events, done, rc, ep)
    report["wall_s"] = round(time.monotonic() - t0, 1)
    from sim_world.recording import write_json_atomic

    write_json_atomic(out / "nemesis.json", report)
    return report


def check(spec: Any, schedule: list[Fault], run_dir: Path, out: Path, seen: list[dict[str, Any]],
          done: list[dict[str, Any]], rc: int, endpoint: str) -> dict[str, Any]:
    """The invariants of a nemesis run (module docstring); each a list of problems, empty
    when it holds."""
    from sim_world.engine import InprocEngine

    problems: dict[str, list[str]] = {k: [] for k in (
        "ended_complete", "reproducible", "every_tick_once", "failures_detected", "router_outages_seen",
        "maps_reconverged", "no_crash", "no_orphan")}
    summary: dict[str, Any] = {}
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        problems["ended_complete"].append(f"no summary: {exc}")
    if rc != 0 or not summary.get("complete") or summary.get("end_reason") != "duration":
        problems["ended_complete"].append(f"exit {rc}, end_reason {summary.get('end_reason')}, "
                                          f"incomplete because {summary.get('incomplete_because')}")
    ref = out / "reference"
    InprocEngine(spec, out=ref).run()
    for name in ("trajectory.csv", "metrics.csv"):
        a, b = run_dir / name, ref / name
        if not a.exists() or a.read_bytes() != b.read_bytes():
            problems["reproducible"].append(f"{name} differs from the single-process engine's")
    ticks = []
    with contextlib.suppress(OSError):
        ticks = [int(line.split(",", 1)[0]) for line in (run_dir / "metrics.csv").read_text().splitlines()[1:]]
    if ticks != list(range(spec.max_ticks + 1)):
        problems["every_tick_once"].append(f"{len(ticks)} rows, not ticks 0…{spec.max_ticks} once each")
    events: list[dict[str, Any]] = []
    with contextlib.suppress(OSError, ValueError):
        events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]

    def seen_at(kind: str, k: int, uav: int | None = None) -> bool:
        return any(e["event"] == kind and k <= e["tick"] <= k + 1 and (uav is None or e.get("uav") == uav)
                   for e in events)

    for f in schedule:
        end = round((f.until or 0) / T)
        checks: dict[str, list[tuple[str, int, int | None]]] = {
            "kill": [("uav_failed", f.tick, f.uav), ("uav_restarted", end, f.uav)],
            "freeze": [("uav_frozen", f.tick, f.uav), ("uav_thawed", end, f.uav)],
            "partition": [("partitioned", f.tick, None), ("healed", end, None)]}
        for kind, k, uav in checks.get(f.kind, []):
            if not seen_at(kind, k, uav):
                problems["failures_detected"].append(f"{f.kind} at tick {f.tick}: no {kind} at tick {k} (±1)")
    # recorded, or seen live (an outage shortly before a world kill may have been recorded after
    # the checkpoint the run resumed from, and cut with the rest)
    lost = max(sum(e.get("event") == "router_lost" for e in x) for x in (seen, events))
    back = max(sum(e.get("event") == "router_back" for e in x) for x in (seen, events))
    outages = sum(1 for d in done if d["kind"] == "router")
    if lost < outages or back < outages:
        problems["router_outages_seen"].append(f"{outages} outages, {lost} router_lost and {back} router_back seen")
    recov = summary.get("map_recovery_ticks") or []
    kills = sum(1 for f in schedule if f.kind == "kill")
    if len(recov) < kills or any(r > RESTART_RECOVERY_BOUND for r in recov):
        problems["maps_reconverged"].append(f"{kills} restarts, map recovery ticks {recov} "
                                            f"(bound {RESTART_RECOVERY_BOUND})")
    heals = sum(1 for f in schedule if f.kind == "partition")
    reconv = [e["ticks"] for e in events if e["event"] == "map_reconverged"]
    if len(reconv) < heals * spec.uavs or any(r > RECONVERGE_BOUND for r in reconv):
        problems["maps_reconverged"].append(f"{heals} heals × {spec.uavs} UAVs, reconvergence ticks {reconv} "
                                            f"(bound {RECONVERGE_BOUND})")
    for log in sorted(out.rglob("*.log")):
        with contextlib.suppress(OSError):
            if "Traceback" in log.read_text(errors="replace"):
                problems["no_crash"].append(f"a traceback in {log.relative_to(out)}")
    ours = {os.getpid()}
    pid = os.getpid()
    while pid > 1:  # this process and whoever started it may name the directory too
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
        ours.add(pid)
    left = [(p, c) for marker in (str(out), endpoint) for p, c in live_processes(marker) if p not in ours]
    if left:
        problems["no_orphan"].append(f"{len(left)} processes left: {left[0][1][:120]}")
    injected: dict[str, int] = {}
    for f in schedule:
        injected[f.kind] = injected.get(f.kind, 0) + 1
    return {
        "ok": not any(problems.values()),
        "seed": int(spec.seed), "uavs": spec.uavs, "duration_s": spec.duration_s,
        "faults_injected": injected,
        "faults_survived": len(schedule) if not any(problems.values()) else None,
        "ticks_recorded": len(ticks),
        "ticks_expected": spec.max_ticks + 1,
        "data_lost": "none" if not problems["reproducible"] and not problems["every_tick_once"] else "see invariants",
        "invariants": {k: (v or "ok") for k, v in problems.items()},
        "infrastructure_faults_done": done,
        "schedule": [asdict(f) for f in schedule],
    }
