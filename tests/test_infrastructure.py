"""Faults of the infrastructure itself: the router dies and comes back, the world is frozen,
the world is stopped while it waits.

A lockstep run pauses while its world has lost the router (or could not run), and resumes
exactly: no UAV is failed for it, no tick is lost or doubled, and the trajectory equals the
uninterrupted run's. Past the grace the run ends honestly. In realtime the clock goes on
while the router is gone (the UAVs fly their last commands, ticks are recorded as usual,
agents miss them) and who is really gone is settled when it is back.
"""

from __future__ import annotations

import asyncio
import os
import signal
import sys

import pytest

from antiflock_agents.bus import BoundedQueue, LivelinessChange, ZenohBus, zenoh_config
from antiflock_agents.keys import RunKeys
from antiflock_agents.mission import MissionSpec
from deploy.procs import free_port, python_cmd
from sim_world.engine import InprocEngine
from sim_world.world_proc import EXIT_INCOMPLETE

from .zharness import Observer, Run, exit_of

pytestmark = pytest.mark.integration

OUTAGE_S = 1.8  # how long the router stays dead: the fault, not a readiness wait


def _router(pg, ep: str, name: str = "router"):
    r = pg.start(name, python_cmd("router", "--listen", ep), pipe_stdout=True)
    r.wait_line(lambda s: s.startswith("READY"), timeout=30)
    return r


def _inproc(spec: MissionSpec, tmp_path) -> str:
    InprocEngine(spec, out=tmp_path / "inproc").run()
    return (tmp_path / "inproc" / "trajectory.csv").read_text()


def _contiguous(run: Run) -> int:
    rows = (run.out / "metrics.csv").read_text().splitlines()[1:]
    ticks = [int(r.split(",")[0]) for r in rows]
    assert ticks == list(range(len(ticks)))  # no tick lost, none doubled
    return len(ticks)


async def _kill_router_and_restart(pg, router, ep: str) -> None:
    os.kill(router.pid, signal.SIGKILL)
    await exit_of(router)
    await asyncio.sleep(OUTAGE_S)
    await asyncio.to_thread(_router, pg, ep, "router-again")


async def test_a_router_that_dies_and_comes_back_pauses_a_lockstep_run_and_it_resumes_exactly(tmp_path, pg):
    spec = MissionSpec(seed=12, duration_s=120.0, stop_coverage=None)
    async with asyncio.timeout(180):
        ep = f"tcp/127.0.0.1:{free_port()}"
        router = await asyncio.to_thread(_router, pg, ep)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(100)
        await _kill_router_and_restart(pg, router, ep)
        assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["complete"] and s["uavs_failed"] == 0 and sum(s["deadline_misses"].values()) == 0, s
    events = [e["event"] for e in run.events()]
    assert "router_lost" in events and "router_back" in events and "uav_failed" not in events
    assert _contiguous(run) == 601
    assert (run.out / "trajectory.csv").read_text() == _inproc(spec, tmp_path)
    assert all(run.child(f"agent-{i}").popen.wait() == 0 for i in range(5))


@pytest.mark.long
async def test_in_realtime_the_clock_goes_on_while_the_router_is_gone(tmp_path, pg):
    spec = MissionSpec(seed=13, duration_s=40.0, stop_coverage=None)  # 201 ticks, 20 s of wall time at 2x
    async with asyncio.timeout(180):
        ep = f"tcp/127.0.0.1:{free_port()}"
        router = await asyncio.to_thread(_router, pg, ep)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_world("realtime", 2.0)
            for i in range(spec.uavs):
                run.start_agent(i)
            await obs.until_tick(40)
        await _kill_router_and_restart(pg, router, ep)
        assert await run.wait_world(120) == 0
    s = run.summary()
    assert s["complete"] and s["uavs_failed"] == 0, s
    assert _contiguous(run) == 201  # recorded as usual meanwhile
    assert sum(s["deadline_misses"].values()) > 0  # the agents missed ticks while cut off
    events = [e["event"] for e in run.events()]
    assert "router_lost" in events and "router_back" in events and "uav_failed" not in events


@pytest.mark.long
async def test_a_router_gone_past_the_grace_ends_the_run_honestly(tmp_path, pg):
    spec = MissionSpec(seed=14, duration_s=400.0, stop_coverage=None)
    async with asyncio.timeout(120):
        ep = f"tcp/127.0.0.1:{free_port()}"
        router = await asyncio.to_thread(_router, pg, ep)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_world("lockstep", 1.0, "--router-grace", "3")
            agents = [run.start_agent(i, 3000, True, "--world-timeout", "5") for i in range(spec.uavs)]
            await obs.until_tick(50)
        os.kill(router.pid, signal.SIGKILL)
        assert await run.wait_world(60) == EXIT_INCOMPLETE
        codes = [await exit_of(a) for a in agents]
    s = run.summary()
    assert s["end_reason"] == "router_lost" and not s["complete"] and s["uavs_failed"] == 0
    assert codes == [3] * 5  # "the world is gone (no router within 5 s)": each says so and leaves
    assert "no router" in agents[0].log_path.read_text()
    _contiguous(run)


@pytest.mark.parametrize("freeze_s, grace, exact", [(5.0, "30", True), (5.0, "1.5", False)],
                         ids=["within-the-grace", "past-the-grace"])
@pytest.mark.long
async def test_a_frozen_world(tmp_path, pg, freeze_s, grace, exact):
    """SIGSTOP of the world longer than its link lease (3 s here): the router drops it, its
    agents see its token vanish. Within their grace they wait, and after SIGCONT the run goes
    on exactly; past it they leave with a clear status and the run is not complete."""
    spec = MissionSpec(seed=15, duration_s=150.0, stop_coverage=None)
    async with asyncio.timeout(180):
        ep = f"tcp/127.0.0.1:{free_port()}"
        await asyncio.to_thread(_router, pg, ep)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            world = run.start_world("lockstep", 1.0, "--cfg", "transport/link/tx/lease:3000", "--router-grace", "20")
            agents = [run.start_agent(i, 3000, True, "--world-grace", grace) for i in range(spec.uavs)]
            await obs.until_tick(60)
            os.kill(world.pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(freeze_s)  # the fault's length
            finally:
                os.kill(world.pid, signal.SIGCONT)
            rc = await run.wait_world(120)
        codes = [await exit_of(a) for a in agents]
    s = run.summary()
    _contiguous(run)
    if exact:
        assert rc == 0 and s["complete"] and codes == [0] * 5, s.get("incomplete_because")
        assert (run.out / "trajectory.csv").read_text() == _inproc(spec, tmp_path)
    else:
        assert rc == EXIT_INCOMPLETE and not s["complete"] and codes == [3] * 5
        assert "the world is gone" in agents[0].log_path.read_text()
        assert any("lost to something the scenario did not do" in why for why in s["incomplete_because"])


async def test_sigterm_ends_a_world_that_waits_for_its_agents_at_once(tmp_path, pg):
    spec = MissionSpec(seed=16, duration_s=30.0)
    async with asyncio.timeout(60):
        ep = f"tcp/127.0.0.1:{free_port()}"
        await asyncio.to_thread(_router, pg, ep)
        run = Run(tmp_path, spec, pg, ep)
        world = run.start_world()  # no agents: it waits for them
        async with ZenohBus(zenoh_config(connect=[ep])) as bus:
            seen: BoundedQueue[LivelinessChange] = BoundedQueue(16)
            bus.watch_liveliness(RunKeys(run.run_id).all_worlds_alive, seen)
            while not (await seen.get()).alive:  # its token: it is up and waiting
                pass
        world.popen.send_signal(signal.SIGTERM)
        rc = await exit_of(world, 5)
    assert rc == 130
    log = world.log_path.read_text()
    assert "antiflock world: interrupted after 0 ticks" in log and "Traceback" not in log
    s = run.summary()
    assert s["end_reason"] == "interrupted" and not s["complete"]


def test_the_world_command_says_how_long_it_waits():
    import subprocess

    out = subprocess.run([sys.executable, "-m", "deploy.cli", "world", "--help"], capture_output=True, text=True,
                         timeout=60).stdout
    assert "--router-grace" in out and "--wait-agents" in out
