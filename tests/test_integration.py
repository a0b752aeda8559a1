"""Async integration tests: router, world and agents as real processes over Zenoh.

Loopback only, ports chosen at runtime, multicast scouting off, a run id per run,
readiness on events, every child stopped and reaped in ``finally``, a hard timeout on
each test, and a check that no process of the test is left behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from antiflock_agents.beacon import Beacon
from antiflock_agents.keys import RunKeys
from antiflock_agents.mission import Event, MissionSpec, RadioConfig
from antiflock_agents.params import Params
from antiflock_agents.wire import SCHEMA_VERSION, CommandMsg, decode_radio, decode_tick, encode
from deploy.launcher import start_router
from deploy.procs import python_cmd
from sim_world.engine import InprocEngine
from sim_world.world_proc import EXIT_INCOMPLETE

from .zharness import (
    Observer,
    Run,
    Stamped,
    cli_child,
    exit_of,
    kill_leftovers,
    launcher_ready,
    leftover_pids,
    leftovers,
    wait_gone,
)

pytestmark = pytest.mark.integration




def trajectory(path: Path) -> str:
    return (path / "trajectory.csv").read_text()


def inproc_trajectory(spec: MissionSpec, tmp: Path) -> str:
    InprocEngine(spec, out=tmp / "inproc").run()
    return trajectory(tmp / "inproc")


#: the per-run metrics both engines compute (docs/outputs.md): equal in lockstep
RUN_METRICS = ("neighbour_age_uavs", "neighbour_age_samples", "neighbour_age_ticks_mean", "neighbour_age_s_mean",
               "neighbour_age_ticks_p99", "neighbour_age_s_p99", "neighbour_age_overflow", "neighbour_age_ticks_hist",
               "map_staleness_mean", "map_staleness_cells_mean", "map_staleness_p99", "map_staleness_samples",
               "map_staleness_clamped", "duplicated_coverage", "duplicated_entries", "coverage_entries",
               "duplicate_window_s", "min_separation_m", "separation_violations")


def run_metrics(run_dir: Path) -> dict[str, object]:
    s = json.loads((run_dir / "summary.json").read_text())
    return {k: s[k] for k in RUN_METRICS}


def test_cli_default_run_completes_and_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--seed", "1", "--duration", "20",
                           "--target", "0", "--out", str(out), "--quiet", "--no-plots"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    s = __import__("json").loads((out / "summary.json").read_text())
    assert s["engine"] == "zenoh" and s["complete"] and s["ticks"] == 101 and s["end_reason"] == "duration"
    assert s["agent_exit_codes"] == {f"agent-{i}": 0 for i in range(5)}
    assert s["messages_rejected"] == 0 and s["uavs_failed"] == 0
    for key in ("bytes_per_uav_s", "messages_sent", "messages_delivered", "messages_dropped",
                "latency_ms_p50", "latency_ms_p99"):
        assert key in s
    assert leftovers(str(out)) == []


def test_run_against_a_router_that_is_not_there_fails_clearly(tmp_path):
    from deploy.procs import free_port

    out = tmp_path / "run"
    dead = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--connect", dead, "--duration", "10",
                           "--out", str(out), "--quiet", "--no-plots"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "is a router listening there? (nothing was started)" in proc.stderr and dead in proc.stderr
    assert "Traceback" not in proc.stderr
    assert leftovers(str(out)) == []


async def test_equivalence_with_inproc_over_300_ticks(tmp_path, pg):
    spec = MissionSpec(seed=3, duration_s=64.0, stop_coverage=None)  # 321 ticks
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            assert await run.wait_world(120) == 0
            telemetry = []
            while not obs.swarm.empty():
                telemetry.append(json.loads(obs.swarm.get_nowait().payload))
        assert run.summary()["ticks"] == 321
        assert trajectory(run.out) == inproc_trajectory(spec, tmp_path)
    # and so are the per-run metrics: the agents' neighbour ages, map staleness, duplicated coverage
    assert run_metrics(run.out) == run_metrics(tmp_path / "inproc")
    assert run_metrics(run.out)["neighbour_age_uavs"] == 5 and run_metrics(run.out)["neighbour_age_samples"] > 0
    # the swarm telemetry of tick k carries the recorded poses and commands of tick k
    rows = {(int(r["tick"]), int(r["uav"])): r for r in csv.DictReader(trajectory(run.out).splitlines())}
    assert len(telemetry) > 200 and telemetry[-1]["tick"] == 320
    for tel in telemetry:
        for u in tel["uavs"]:
            r = rows[(tel["tick"], u["id"])]
            assert (u["x"], u["y"], u["w"]) == (round(float(r["x"]), 3), round(float(r["y"]), 3),
                                                round(float(r["w"]), 5))


@pytest.mark.long
async def test_fifty_agent_processes_fly_the_inproc_trajectory(tmp_path, pg):
    """A dense swarm (its deltas relayed in the dense form, a shared decoder in the
    single-process engine): 50 agent processes in lockstep give the same trajectory."""
    spec = MissionSpec(uavs=50, seed=5, duration_s=12.0, stop_coverage=None)  # 61 ticks
    async with asyncio.timeout(240):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        run.start_all()
        assert await run.wait_world(200) == 0
        s = run.summary()
        assert s["ticks"] == 61 and s["complete"]
        assert trajectory(run.out) == inproc_trajectory(spec, tmp_path)


async def test_sigkill_marks_uav_failed_and_the_rest_go_on(tmp_path, pg):
    spec = MissionSpec(seed=2, duration_s=60.0, stop_coverage=None)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(40)
            os.kill(run.child("agent-2").pid, signal.SIGKILL)
            failed = await obs.until_event(lambda e: e["event"] == "uav_failed")
            assert failed["uav"] == 2 and failed["reason"] == "liveliness lost"
            # the world had not advanced beyond the tick after agent 2's last answer
            assert failed["tick"] - failed["last_answer_tick"] <= 1
            assert await run.wait_world(120) == EXIT_INCOMPLETE  # a UAV lost to no scripted event
    s = run.summary()
    assert s["uavs_failed"] == 1 and s["end_reason"] == "duration" and s["ticks"] == 301
    assert s["finished"] and not s["complete"] and [e["uav"] for e in s["unscripted_losses"]] == [2]
    assert "lost to something the scenario did not do: [2]" in s["incomplete_because"][0]
    assert s["deadline_misses"]["2"] == 0  # seen through liveliness, not a missed deadline
    import csv
    rows = list(csv.DictReader(trajectory(run.out).splitlines()))
    last = [r for r in rows if int(r["tick"]) == 300]
    assert [r["alive"] for r in last] == ["1", "1", "0", "1", "1"]
    # removed: it stopped where it failed
    assert len({(r["x"], r["y"]) for r in rows if r["uav"] == "2" and int(r["tick"]) >= failed["tick"]}) == 1


async def test_sigstop_then_sigcont_counts_misses_and_rejoins(tmp_path, pg):
    spec = MissionSpec(seed=4, duration_s=40.0, stop_coverage=None, deadline_s=0.5)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(30)
            agent = run.child("agent-1")
            os.kill(agent.pid, signal.SIGSTOP)
            try:
                missed = await obs.until_event(lambda e: e["event"] == "deadline_missed")
                assert missed["uav"] == 1
                await obs.until_tick(missed["tick"] + 20)  # the others fly on without it
            finally:
                os.kill(agent.pid, signal.SIGCONT)
            back = await obs.until_event(lambda e: e["event"] == "agent_rejoined")
            assert back["uav"] == 1 and back["misses"] >= 20
            assert await run.wait_world(120) == EXIT_INCOMPLETE  # lockstep ticks missed, not scripted
    s = run.summary()
    assert s["uavs_failed"] == 0 and s["deadline_misses"]["1"] >= 20 and not s["complete"]
    assert any("lockstep ticks missed" in why for why in s["incomplete_because"])
    assert all(v == 0 for k, v in s["deadline_misses"].items() if k != "1")


async def test_agents_without_a_scenario_file_ask_the_world_and_fly_the_same(tmp_path, pg):
    spec = MissionSpec(seed=6, duration_s=20.0, stop_coverage=None)
    async with asyncio.timeout(120):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        for i in range(spec.uavs):  # before the world: they wait for it to answer
            run.start_agent(i, scenario_file=False)
        run.start_world()
        assert await run.wait_world(100) == 0
    assert run.summary()["ticks"] == 101
    assert trajectory(run.out) == inproc_trajectory(spec, tmp_path)


def test_agent_without_a_scenario_and_no_world_fails_clearly(tmp_path, pg):
    ep = start_router(pg)
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "agent", "--id", "0", "--run-id", "t-nobody",
                           "--connect", ep, "--world-timeout", "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "--scenario: not given, and no world of run 't-nobody' answered" in proc.stderr
    assert "Traceback" not in proc.stderr


async def test_agent_interrupted_while_asking_for_the_scenario_exits_cleanly(tmp_path, pg):
    ep = start_router(pg)
    argv = python_cmd("agent", "--id", "0", "--run-id", "t-nobody", "--connect", ep, "--world-timeout", "60")
    with cli_child(argv) as proc:
        async with asyncio.timeout(60):
            assert proc.stderr is not None
            seen: list[str] = []
            while not any("asking the world of run t-nobody" in line for line in seen):
                line = await asyncio.to_thread(proc.stderr.readline)
                assert line, f"the agent exited early: {seen}"
                seen.append(line)
            proc.send_signal(signal.SIGTERM)
            rest = await asyncio.to_thread(proc.stderr.read)
            assert await asyncio.to_thread(proc.wait) == 130
        assert "antiflock agent 0: interrupted" in rest and "Traceback" not in rest


@pytest.mark.long
async def test_freeze_longer_than_the_lease_fails_the_uav_and_it_rejoins_after_reconnecting(tmp_path, pg):
    """SIGSTOP past the agent's link lease: the router drops its session, the world marks
    the UAV failed (liveliness lost); after SIGCONT the agent's client reconnects, its token
    reappears and its next answer brings the UAV back."""
    # long enough that the lease (1 s, noticed within a few) expires well before the end:
    # the frozen agent is not waited for, so ticks run at full speed meanwhile
    spec = MissionSpec(seed=4, duration_s=800.0, stop_coverage=None, deadline_s=0.5)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_world()
            for i in range(spec.uavs):
                run.start_agent(i, lease_ms=1000)
            await obs.until_tick(30)
            agent = run.child("agent-1")
            os.kill(agent.pid, signal.SIGSTOP)
            try:
                failed = await obs.until_event(lambda e: e["event"] == "uav_failed")
                assert failed["uav"] == 1 and failed["reason"] == "liveliness lost"
            finally:
                os.kill(agent.pid, signal.SIGCONT)
            back = await obs.until_event(lambda e: e["event"] == "uav_rejoined")
            assert back["uav"] == 1 and back["tick"] > failed["tick"]
            assert await run.wait_world(120) == EXIT_INCOMPLETE  # it was lost (for a while) unscripted
    s = run.summary()
    assert s["end_reason"] == "duration" and s["uavs_failed"] == 0 and s["deadline_misses"]["1"] >= 1
    assert not s["complete"] and [e["uav"] for e in s["unscripted_losses"]] == [1]
    rows = [r for r in csv.DictReader(trajectory(run.out).splitlines()) if r["uav"] == "1"]
    assert rows[-1]["alive"] == "1"
    moving_after = {(r["x"], r["y"]) for r in rows if int(r["tick"]) > back["tick"]}
    assert len(moving_after) > 10  # it flies again


async def test_malformed_payloads_are_counted_and_ignored(tmp_path, pg):
    spec = MissionSpec(seed=5, duration_s=40.0, stop_coverage=None)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        keys = __import__("antiflock_agents.keys", fromlist=["RunKeys"]).RunKeys(run.run_id)
        b = Beacon(1, 0, 1.0, 2.0, 0.0, 1, True, (), b"\x01\x90")
        zid = "0123456789abcdef"
        good = encode(CommandMsg(0, 10**6, 0.0, 0.0, 0.0, 0, Beacon(0, 0, 1.0, 2.0, 0.0, 1, True, (), b"\x01\x90"),
                                 zid))
        bad_commands = [
            b"\xc1garbage",  # not msgpack
            good[: len(good) // 2],  # truncated
            msgpack.packb([SCHEMA_VERSION + 1, *msgpack.unpackb(good)[1:]]),  # wrong version
            encode(CommandMsg(1, 5, 0.0, 0.0, 0.0, 0, b, zid)),  # spoofed: uav 1's command on uav 0's key
            msgpack.packb([SCHEMA_VERSION, "cmd", 0, 5, float("nan"), 0.0, 0.0, 0, [], zid]),  # NaN, bad beacon
        ]
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(20)
            for p in bad_commands:
                obs.publish(keys.command(0), p)
            for p in (b"", b"\x93\x01\x02",
                      msgpack.packb([SCHEMA_VERSION, "tick", 2, 25, 0.0, 0.0, 0.0, [], zid, zid, False])):
                obs.publish(keys.tick(1), p)  # garbage, wrong arity, and uav 2's tick on uav 1's key
            await obs.until_tick(60)
            assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["complete"] and s["messages_rejected"] == len(bad_commands), s["rejected_reasons"]
    reasons = " ".join(s["rejected_reasons"])
    assert "not msgpack" in reasons and "wrong schema version" in reasons and "uav differs from its key" in reasons
    assert s["agents"]["1"]["messages_rejected"] == 3
    # the run itself was not disturbed: same trajectories as the single-process engine
    assert trajectory(run.out) == inproc_trajectory(spec, tmp_path)


async def test_maps_converge_after_loss_stops(tmp_path, pg):
    """30% loss for 30 s, then none: within the documented bound (D + 3 ticks, D = 1 hop
    here, everyone in range) every agent's map equals the group's element-wise max."""
    params = Params(area_w=800, area_h=800, layer=100, Rc=3000)
    spec = MissionSpec(params=params, uavs=5, seed=6, duration_s=40.0, stop_coverage=None,
                       radio=RadioConfig(loss=0.3), events=(Event(30.0, "radio", radio={"loss": 0.0}),))
    bound = 1 + 3
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        run.start_all()
        assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["messages_dropped"] > 0
    with np.load(run.out / "maps.npz") as z:
        maps = [z[f"uav{i}"] for i in range(5)]
    last = s["ticks"] - 1
    # every stamp that some agent holds and that was made at least ``bound`` ticks before
    # the end must have reached everybody: each map dominates the group's older knowledge
    clip = last + 1 - bound
    older = np.maximum.reduce([np.where(m > clip, 0, m) for m in maps])
    assert older.max() > 0
    for m in maps:
        assert (m >= older).all()
    assert sum(a["resync_requests"] for a in s["agents"].values()) > 0  # the resync path was exercised


async def test_two_runs_on_one_router_do_not_hear_each_other(tmp_path, pg):
    a_spec = MissionSpec(uavs=3, seed=7, duration_s=30.0, stop_coverage=None)
    b_spec = MissionSpec(uavs=3, seed=8, duration_s=30.0, stop_coverage=None)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        a = Run(tmp_path, a_spec, pg, ep, name="a")
        b = Run(tmp_path, b_spec, pg, ep, name="b")
        a.start_all()
        b.start_all()
        assert await a.wait_world(120) == 0
        assert await b.wait_world(120) == 0
    for run, spec in ((a, a_spec), (b, b_spec)):
        s = run.summary()
        assert s["messages_rejected"] == 0 and s["late_commands"] == 0
        assert trajectory(run.out) == inproc_trajectory(spec, tmp_path / run.name)


def _tick_and_radio_keys(run: Run, uavs: int) -> dict[str, tuple[str, int]]:
    """The world's tick and radio keys of a run, each to its kind and UAV."""
    keys = RunKeys(run.run_id)
    return {keys.tick(i): ("tick", i) for i in range(uavs)} | {keys.radio(i): ("radio", i) for i in range(uavs)}


async def test_realtime_run_delays_radio_by_timers(tmp_path, pg):
    """Deliveries measured on the bus, not the latency the world says it drew: sender j's
    tick k and every radio message carrying j's beacon of tick k, each with the time the
    router stamped it on arrival (``Stamped``)."""
    speed = 4.0
    spec = MissionSpec(seed=9, duration_s=20.0, stop_coverage=None,
                       radio=RadioConfig(latency="constant", latency_ms=300.0))
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        kind = _tick_and_radio_keys(run, spec.uavs)
        with Stamped(ep, list(kind)) as bus:  # subscribed before the world exists: it sees tick 0
            async with Observer(ep, run.run_id) as obs:
                # realtime at 4x: 20 s simulated in about 5 s of wall time
                run.start_world(clock="realtime", speed=speed)
                for i in range(spec.uavs):
                    run.start_agent(i)
                await obs.until_tick(50)
                assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["clock"] == "realtime" and s["ticks"] == 101 and s["uavs_failed"] == 0
    # what the world drew for each delivery (a constant here): its report, not a measurement
    assert s["latency_ms_p50"] == pytest.approx(300.0) and s["latency_ms_p99"] == pytest.approx(300.0)
    assert s["messages_delivered"] > 0 and "tick_jitter_ms_p99" in s
    # agents heard one another although no tick message carried a beacon
    assert sum(a["beacons_heard"] for a in s["agents"].values()) > 0

    assert all(stamp is not None for _, _, stamp in bus.samples), "the router stamps what it forwards"
    assert len({stamp[0] for _, _, stamp in bus.samples if stamp}) == 1  # one clock: the router's
    sent: dict[tuple[int, int], int] = {}  # (uav, tick) -> when the world's tick k to it reached the router
    radio: list[tuple[int, Beacon, int]] = []  # (receiver, beacon, when its message reached the router)
    batches: list[tuple[int, set[int], int]] = []  # per radio message: receiver, ticks sent, beacons
    for key, payload, stamp in bus.samples:
        assert stamp is not None
        what, i = kind[key]
        if what == "tick":
            t = decode_tick(payload, i)
            assert t.realtime and t.beacons == ()  # realtime: beacons travel only on the radio keys
            sent[(i, t.tick)] = stamp[1]
        else:
            m = decode_radio(payload, i)
            assert all(m.tick == b.tick + 2 for b in m.beacons)  # 1.5 ticks: heard at the next tick start
            radio += [(m.uav, b, stamp[1]) for b in m.beacons]
            batches.append((m.uav, {b.tick for b in m.beacons}, len(m.beacons)))
    assert sorted({k for _, k in sent}) == list(range(101))
    # A delay counts from the time of the tick the beacon was sent at (as in lockstep), so
    # the tick schedule is taken from the router's stamps: t0 + k·period, t0 the earliest
    # (least late) of them. Every delivery reaches the router at least the configured delay
    # over the speed factor after its tick's scheduled time, less the world's send and hop
    # to the router that the least late tick stamp includes (3 ms): a timer cannot fire
    # early. Load can only delay it, but half of them are within half a period of the delay
    # (a delay counted from when the world ended the tick came a period later).
    floor_ms, period_ns = 300.0 / speed, 200e6 / speed
    unmatched = [b for _, b, _ in radio if (b.sender, b.tick) not in sent]
    assert unmatched == []
    t0 = min(at - k * period_ns for (_, k), at in sent.items())
    delays = sorted((at - t0 - b.tick * period_ns) / 1e6 for _, b, at in radio)
    assert delays[0] >= floor_ms - 3.0, delays[:10]
    assert delays[len(delays) // 2] < floor_ms + period_ns / 2e6, delays[len(delays) // 2]
    assert all(j != b.sender for j, b, _ in radio)
    # one message per receiver and instant: with a constant latency, everything sent at one
    # tick reaches a receiver in one message, and several beacons often share it
    assert all(len(ticks) == 1 for _, ticks, _ in batches)
    assert len({(j, min(ticks)) for j, ticks, _ in batches}) == len(batches)
    assert any(n > 1 for _, _, n in batches)
    # many were measured: (nearly) every message the world routed; no more than it routed
    # (a timer still running when it closed its session never fires)
    assert max(100, s["messages_delivered"] // 2) <= len(delays) <= s["messages_delivered"]


async def test_a_realtime_beacon_arriving_just_after_a_tick_started_is_heard_at_the_next(tmp_path, pg):
    """A latency of 201 ms: every beacon arrives a quarter of a millisecond (at 4×) after the
    tick following its own started, often in the same batch as that tick's message; the
    agents must still hear it only at the tick after (as lockstep does), never earlier."""
    spec = MissionSpec(seed=9, duration_s=20.0, stop_coverage=None,
                       radio=RadioConfig(latency="constant", latency_ms=201.0))
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        run.start_world(clock="realtime", speed=4.0)
        for i in range(spec.uavs):
            run.start_agent(i)
        assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["clock"] == "realtime" and s["messages_delivered"] > 0
    hist = s["neighbour_age_ticks_hist"]  # ages of the neighbour poses the policies were given
    assert hist[0] == hist[1] == 0 and hist[2] > 0, hist[:4]


async def test_realtime_beacons_of_whole_tick_latency_travel_inside_the_ticks(tmp_path, pg):
    """With a latency of whole ticks (the default, one tick) a beacon arrives just as a tick
    starts: it goes inside that tick's message, as in lockstep, and the radio keys stay
    silent; each beacon of tick k is in tick k + 2's message (two ticks of latency here)."""
    spec = MissionSpec(seed=9, duration_s=20.0, stop_coverage=None, radio=RadioConfig(latency_ticks=2))
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        kind = _tick_and_radio_keys(run, spec.uavs)
        with Stamped(ep, list(kind)) as bus:
            run.start_world(clock="realtime", speed=4.0)
            for i in range(spec.uavs):
                run.start_agent(i)
            assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["clock"] == "realtime" and s["ticks"] == 101 and s["messages_delivered"] > 0
    assert [key for key, _, _ in bus.samples if kind[key][0] == "radio"] == []
    carried = 0
    for key, payload, _ in bus.samples:
        t = decode_tick(payload, kind[key][1])
        assert all(b.tick == t.tick - 2 and b.sender != t.uav for b in t.beacons)
        carried += len(t.beacons)
    # every delivery the world routed reached the bus, but those due after the last tick
    assert s["messages_delivered"] - 2 * 2 * spec.uavs * (spec.uavs - 1) <= carried <= s["messages_delivered"]
    assert sum(a["beacons_heard"] for a in s["agents"].values()) == carried


def _launched_run(out: Path) -> contextlib.AbstractContextManager[subprocess.Popen[str]]:
    """`antiflock run` for 600 s of simulated mission; world and agents name ``out``."""
    return cli_child([sys.executable, "-m", "deploy.cli", "run", "--seed", "1", "--duration", "600",
                   "--target", "0", "--out", str(out), "--quiet", "--no-plots"], leftovers_of=str(out))


async def test_every_process_says_who_it_is(tmp_path):
    """`ps` names each child by role and identity (docs/deploy.md), so one can be found and
    stopped by name; the command line it was started with follows in brackets."""
    out = tmp_path / "run"
    with _launched_run(out) as proc:
        async with asyncio.timeout(120):
            run_id, ep = launcher_ready(proc, 60)
            async with Observer(ep, run_id) as obs:
                await obs.until_tick(5)
            titles = {Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode().split(" [")[0]
                      for pid in set(leftover_pids(str(out)) + leftover_pids(ep))}
    assert {f"antiflock world run={run_id}", f"antiflock router {ep}",
            *(f"antiflock agent {i} run={run_id}" for i in range(5))} <= titles, titles


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, pytest.param(signal.SIGHUP, marks=pytest.mark.long)],
                         ids=lambda s: s.name)
async def test_ctrl_c_or_sigterm_stops_every_child_and_keeps_the_recording(tmp_path, sig):
    out = tmp_path / "run"
    with _launched_run(out) as proc:
        async with asyncio.timeout(120):
            run_id, ep = launcher_ready(proc, 60)
            async with Observer(ep, run_id) as obs:
                await obs.until_tick(50)
            proc.send_signal(sig)
            rc = await asyncio.to_thread(proc.wait)
        assert rc == 130
        s = json.loads((out / "summary.json").read_text())
        assert s["finished"] and not s["complete"] and s["end_reason"] == "interrupted" and s["ticks"] >= 51
        assert s["incomplete_because"] == ["ended by interrupted, not by its own end condition"]
        rows = (out / "metrics.csv").read_text().splitlines()
        assert len(rows) - 1 == s["ticks"]
        assert leftovers(str(out)) == [] and leftovers(ep) == []


async def test_sigkilled_launcher_leaves_no_process_behind(tmp_path):
    """The launcher cannot clean up after SIGKILL: its children follow it by themselves
    (parent-death signal), the world closing its recording on the way out."""
    out = tmp_path / "run"
    with _launched_run(out) as proc:
        async with asyncio.timeout(120):
            run_id, ep = launcher_ready(proc, 60)
            async with Observer(ep, run_id) as obs:
                await obs.until_tick(30)
            children = sorted(set(leftover_pids(str(out)) + leftover_pids(ep)) - {proc.pid})
            assert len(children) == 7  # router, world, 5 agents
            proc.kill()
            await asyncio.to_thread(proc.wait)
            try:
                await wait_gone(children)  # each gets SIGTERM from the kernel and stops
            finally:
                kill_leftovers(ep)  # the router's command line names only its endpoint
        assert leftovers(str(out)) == [] and leftovers(ep) == []
        s = json.loads((out / "summary.json").read_text())
        assert s["finished"] and not s["complete"] and s["end_reason"] == "interrupted" and s["ticks"] >= 31
        assert len((out / "metrics.csv").read_text().splitlines()) - 1 == s["ticks"]


async def test_sigkilled_launcher_leaves_no_frozen_agent_behind(tmp_path):
    """A frozen agent is a stopped process: it would never act on a SIGTERM from the kernel
    when its launcher dies (the launcher, which sends SIGCONT first, is gone). Agents ask
    for SIGKILL instead: after the launcher's SIGKILL, the frozen agent is gone too."""
    out = tmp_path / "run"
    scen = tmp_path / "frozen.toml"
    scen.write_text('seed = 1\n[mission]\nduration = 600.0\nstop_coverage = 0.99\n[uavs]\ncount = 3\n'
                    '[[events]]\nat = 1.0\nkind = "freeze"\nuav = 1\n')
    argv = [sys.executable, "-m", "deploy.cli", "run", str(scen), "--out", str(out), "--quiet", "--no-plots"]
    with cli_child(argv, leftovers_of=str(out)) as proc:
        async with asyncio.timeout(120):
            run_id, ep = launcher_ready(proc, 60)
            async with Observer(ep, run_id) as obs:
                await obs.until_event(lambda e: e.get("event") == "uav_frozen")
                await obs.until_tick(15)
            children = sorted(set(leftover_pids(str(out)) + leftover_pids(ep)) - {proc.pid})
            states = {pid: Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] for pid in children}
            assert len(children) == 5 and "T" in states.values(), states  # router, world, 3 agents, one stopped
            proc.kill()
            await asyncio.to_thread(proc.wait)
            try:
                await wait_gone(children)
            finally:
                kill_leftovers(ep)
        assert leftovers(str(out)) == [] and leftovers(ep) == []


async def test_world_killed_agents_exit_and_recording_is_complete_to_last_tick(tmp_path, pg):
    spec = MissionSpec(seed=2, duration_s=600.0, stop_coverage=None)
    async with asyncio.timeout(120):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_world()
            for i in range(spec.uavs):  # a short grace: they leave a second after the world is gone
                run.start_agent(i, 3000, True, "--world-grace", "1")
            await obs.until_tick(60)
            os.kill(run.child("world").pid, signal.SIGKILL)
        codes = [await exit_of(run.child(f"agent-{i}")) for i in range(5)]
    assert codes == [3] * 5  # "the world is gone": clean exit with a clear status
    assert "the world is gone" in run.child("agent-0").log_path.read_text()
    rows = (run.out / "metrics.csv").read_text().split("\n")
    assert rows[-1] == ""  # the file ends with a complete line
    ticks = [int(r.split(",")[0]) for r in rows[1:-1]]
    assert ticks == list(range(len(ticks))) and len(ticks) >= 61
    traj = (run.out / "trajectory.csv").read_text().split("\n")
    assert traj[-1] == "" and len(traj) - 2 == 5 * len(ticks)
    s = run.summary()
    assert s["complete"] is False and s["ticks"] <= len(ticks)


# ``run_distributed(spec, out)`` in a process of its own, so that a test can bound it in time:
# the function owns its children and stops them in ``finally``, which a timeout in a thread
# of the test could not interrupt
_RUN_DISTRIBUTED = ("import json, sys; from antiflock_agents.mission import MissionSpec; "
                    "from deploy.launcher import run_distributed; "
                    "run_distributed(MissionSpec.from_dict(json.loads(open(sys.argv[1]).read())), sys.argv[2])")


async def test_injected_events_on_real_processes_replay_the_inproc_run(tmp_path):
    """Kill, freeze/thaw, restart (after a kill, and of a live agent), spawn, partition, heal
    and a radio change, carried out on real processes by the launcher's supervisor at
    their exact ticks: the distributed run equals the single-process one, byte for byte."""
    evs = (Event(10.0, "kill", uav=1), Event(15.0, "freeze", uav=2), Event(20.0, "thaw", uav=2),
           Event(25.0, "restart", uav=3), Event(28.0, "restart", uav=1), Event(30.0, "spawn", uav=5),
           Event(32.0, "partition", groups=((0, 1, 2), (3, 4, 5))), Event(36.0, "heal"),
           Event(38.0, "radio", radio={"loss": 0.2}))
    spec = MissionSpec(seed=3, duration_s=45.0, stop_coverage=None, events=evs)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(spec.to_dict()))
    assert MissionSpec.from_dict(json.loads(spec_file.read_text())) == spec  # the launcher flies this one
    out = tmp_path / "zenoh"
    ep = ""
    try:
        # on the way out (a timeout included) the launcher is killed and reaped, then whatever
        # names its run directory (world, agents)
        with cli_child([sys.executable, "-c", _RUN_DISTRIBUTED, str(spec_file), str(out)],
                       leftovers_of=str(out)) as proc:
            async with asyncio.timeout(180):
                _, ep = await asyncio.to_thread(launcher_ready, proc, 60)
                assert proc.stderr is not None
                rest = await asyncio.to_thread(proc.stderr.read)
                assert await asyncio.to_thread(proc.wait) == 0, rest
    finally:
        # and the router, whose command line names only its endpoint; then until all are gone
        if ep:
            kill_leftovers(ep)
        async with asyncio.timeout(30):
            await wait_gone(leftover_pids(str(tmp_path)) + (leftover_pids(ep) if ep else []))
    assert leftovers(str(tmp_path)) == [] and leftovers(ep) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["supervisor_actions"] == ["kill 1", "freeze 2", "thaw 2", "restart 3", "restart 1", "spawn 5"]
    assert s["uavs_total"] == 6 and s["restarts"] == 2 and s["uavs_failed"] == 0
    assert s["deadline_misses"]["2"] == 25  # frozen from tick 75 to 100
    ev = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    ticks = {(e["event"], e.get("uav")): e["tick"] for e in ev}
    assert ticks[("uav_failed", 1)] == 50 and ticks[("uav_frozen", 2)] == 75 and ticks[("uav_thawed", 2)] == 100
    assert ticks[("uav_restarted", 3)] == 125 and ticks[("uav_spawned", 5)] == 150
    assert trajectory(out) == inproc_trajectory(spec, tmp_path)
    assert run_metrics(out) == run_metrics(tmp_path / "inproc")  # the restarted agents' ages from their restart


async def test_sigterm_stops_an_agent_cleanly_and_the_world_goes_on(tmp_path, pg):
    spec = MissionSpec(seed=1, duration_s=30.0, stop_coverage=None)
    async with asyncio.timeout(120):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(30)
            agent = run.child("agent-3")
            agent.popen.send_signal(signal.SIGTERM)
            assert await exit_of(agent) == 0
            failed = await obs.until_event(lambda e: e["event"] == "uav_failed")
            assert failed["uav"] == 3
            assert await run.wait_world(120) == EXIT_INCOMPLETE  # its UAV was lost to no scripted event
    assert "stopped by signal" in agent.log_path.read_text()
    s = run.summary()
    assert s["uavs_failed"] == 1 and s["end_reason"] == "duration" and not s["complete"]


async def test_pieces_started_by_hand_with_two_host_supervisors(tmp_path, pg):
    """The multi-machine layout on one machine: a router, the world, and two `antiflock host`
    supervisors each running part of the swarm; a kill event reaches an agent of the second
    host through its supervisor, and the run equals the single-process one."""
    scen = tmp_path / "s.toml"
    scen.write_text('seed = 4\n[mission]\nduration = 40.0\nstop_coverage = false\n'
                    '[[events]]\nat = 20.0\nkind = "kill"\nuav = 4\n')
    resolved = tmp_path / "scenario.json"
    assert subprocess.run([sys.executable, "-m", "deploy.cli", "scenario", "resolve", str(scen), "--out",
                           str(resolved)], timeout=60).returncode == 0
    spec = MissionSpec.from_dict(__import__("json").loads(resolved.read_text()))
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run_id = "hosts-" + os.urandom(3).hex()
        out = tmp_path / "run"
        world = pg.start("world", [sys.executable, "-m", "deploy.cli", "world", "--scenario", str(resolved),
                                   "--run-id", run_id, "--out", str(out), "--connect", ep])
        hosts = [pg.start(f"host-{name}", [sys.executable, "-m", "deploy.cli", "host", "--scenario", str(resolved),
                                           "--run-id", run_id, "--uavs", uavs, "--name", name, "--connect", ep,
                                           "--log-dir", str(tmp_path / f"logs-{name}"), "--exit-with-agents"])
                 for name, uavs in (("a", "0,1,2"), ("b", "3,4"))]
        assert await exit_of(world) == 0
        # every agent left at the end or was killed as scripted: each host says so by its status
        assert [await exit_of(h, 30) for h in hosts] == [0, 0]
    s = __import__("json").loads((out / "summary.json").read_text())
    assert s["uavs_failed"] == 1 and s["event_counts"]["uav_failed"] == 1
    assert "kill agent 4: done" in (tmp_path / "logs" / "host-b.log").read_text()
    assert trajectory(out) == inproc_trajectory(spec, tmp_path)


async def test_a_scripted_kill_of_a_uav_frozen_past_its_lease_completes(tmp_path):
    """Frozen at 1 s, killed at 7 s of a real-time run: its token went with its lease while
    it was frozen, so the kill has no token loss to wait for. The UAV is killed as scripted
    and the run is complete (it waited 15 s and reported a kill that had not happened)."""
    scen = tmp_path / "fk.toml"
    scen.write_text('seed = 1\n[mission]\nduration = 10.0\nstop_coverage = false\n[uavs]\ncount = 3\n'
                    '[[events]]\nat = 1.0\nkind = "freeze"\nuav = 2\n[[events]]\nat = 7.0\nkind = "kill"\nuav = 2\n')
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "deploy.cli", "run", str(scen), "--clock", "realtime", "--out", str(out),
            "--quiet", "--no-plots"]
    with cli_child(argv, leftovers_of=str(out)) as proc:
        async with asyncio.timeout(90):
            assert await asyncio.to_thread(proc.wait) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["uavs_failed"] == 1, s["incomplete_because"]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "lost_contact_while_frozen" and e["uav"] == 2 for e in events)
