"""A rogue client on the bus: what it may try, and what a run does about it.

Each test runs real processes on loopback with a plain Zenoh client (tests/rogue.py) that
forges what an outsider or a careless user could send: beacons, ticks, commands, supervisor
requests, status, reports, telemetry bombs, fake tokens, a forged scenario, a second agent
with a live agent's id, a second world for a live run, and floods of large junk. Where a
forgery must be ignored, the run's trajectory equals the single-process engine's byte for
byte and the rejection is counted by reason; where it cannot be ignored without
authentication (a copycat that reads the bus and answers with an agent's own id), the run
says so: not complete, exit status 3, the incident named. The same forgeries against a
secure run are in tests/test_secure_run.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from antiflock_agents.bus import zenoh_config
from antiflock_agents.mission import MissionSpec
from antiflock_agents.wire import SCHEMA_VERSION
from deploy.launcher import start_router
from deploy.scenario import load_scenario
from sim_world.engine import InprocEngine
from sim_world.world_proc import EXIT_INCOMPLETE

from .rogue import FAKE, Rogue, V
from .zharness import Observer, Run, cli_child, exit_of, launcher_ready, leftover_pids, leftovers

pytestmark = pytest.mark.integration

# a restart of UAV 4 at 100 s: the launcher's supervisor has an event of the scenario to
# guard, and the forged requests something to be confused with
SCENARIO = """seed = 11
[mission]
duration = 900.0
stop_coverage = false
[[events]]
at = 100.0
kind = "restart"
uav = 4
"""


def _inproc(spec: MissionSpec, out: Path) -> Path:
    InprocEngine(spec, out=out).run()
    return out


def _same_run(a: Path, b: Path) -> None:
    assert (a / "trajectory.csv").read_text() == (b / "trajectory.csv").read_text()
    with np.load(a / "maps.npz") as za, np.load(b / "maps.npz") as zb:
        assert sorted(za.files) == sorted(zb.files)
        for name in za.files:
            assert np.array_equal(za[name], zb[name]), name


def _run_argv(scenario: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "run", str(scenario), "--out", str(out), "--quiet", "--no-plots",
            *extra]


async def _launched_with(tmp_path: Path, attack: str, duration: float = 900.0) -> tuple[int, dict, Path, Rogue]:
    """``antiflock run`` of SCENARIO (``duration`` simulated seconds) with the rogue's
    ``attack`` running until the run ends."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO.replace("duration = 900.0", f"duration = {duration}"))
    out = tmp_path / "run"
    with cli_child(_run_argv(scenario, out), leftovers_of=str(out)) as proc:
        async with asyncio.timeout(240):
            run_id, ep = launcher_ready(proc, 60)
            rogue = Rogue(zenoh_config(connect=[ep]), run_id)
            stop = threading.Event()
            worker = threading.Thread(target=getattr(rogue, attack), args=(stop,), daemon=True)
            try:
                worker.start()
                rc = await asyncio.to_thread(proc.wait)
            finally:
                stop.set()
                await asyncio.to_thread(worker.join, 30)
                rogue.close()
    assert leftovers(str(out)) == []
    return rc, json.loads((out / "summary.json").read_text()), out, rogue


@pytest.mark.long
async def test_the_forgeries_of_a_plain_client_are_rejected_and_change_nothing(tmp_path):
    rc, s, out, rogue = await _launched_with(tmp_path, "barrage")
    assert rogue.rounds >= 20  # the barrage ran over and over during the mission
    assert rc == 0, s.get("incomplete_because")
    assert s["complete"] and s["end_reason"] == "duration" and s["ticks"] == 4501
    assert s["agent_exit_codes"] == {f"agent-{i}": 0 for i in range(5)}
    _same_run(out, _inproc(load_scenario(tmp_path / "s.toml").spec, tmp_path / "inproc"))
    # every forgery was rejected where it arrived, and counted by its reason
    world = s["rejected_reasons"]
    for reason in ("command: not from the process that flies this UAV", "cmd: uav differs from its key",
                   "cmd.w: not a finite number", "command: on a key of no UAV of this run",
                   "agent telemetry: on a key of no UAV of this run", "agent telemetry: not JSON",
                   "liveliness: not a token of this run's schema",
                   "liveliness: a token for a UAV id this run does not have",
                   "report: sent before the mission ended", "cmd: payload: over the cap",
                   "cmd: payload: holds a non-finite number", "cmd: payload: holds nested deeper than 16"):
        assert world.get(reason, 0) > 0, (reason, world)
    agent3 = s["agents"]["3"]["rejected_reasons"]
    for reason in ("tick: beyond the mission's last tick", "tick.tick: not an integer in [0, 1099511627776]",
                   "tick: not from this agent's world", "tick: wrong schema version",
                   "tick: addressed to another process of this UAV", "status: not from this agent's world",
                   "status: ended at a tick older than one already seen",
                   "liveliness: a second world token for this run"):
        assert agent3.get(reason, 0) > 0, (reason, agent3)
    assert any(r.startswith("radio") for r in agent3), agent3  # beacons outside ticks, in lockstep
    sup = s["supervisor_rejected"]
    for reason in ("request: not from this run's world", "request: names no event of the scenario",
                   "request: differs from the scenario's event it names"):
        assert sup.get(reason, 0) > 0, (reason, sup)
    assert s["supervisor_actions"] == ["restart 4"]  # only the scenario's own event
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    refused = [e for e in events if e["event"] == "duplicate_agent_refused"]
    assert refused and refused[0]["uav"] == 3 and refused[0]["zid"] == FAKE
    assert any(e["event"] == "duplicate_world_refused" for e in events)
    # however varied the junk, the summary stays small and its reasons few
    assert len(world) <= 49 and (out / "summary.json").stat().st_size < 100_000
    assert s["messages_rejected"] > 2000


@pytest.mark.long
async def test_a_copycat_that_reads_the_bus_is_detected_and_the_run_ends_honestly(tmp_path):
    """Without authentication, a client that reads agent 3's id and each tick's pose off the
    bus can answer for agent 3 before it does. The world cannot tell which answer is real,
    but it sees two answers for one tick: the run is not complete and says why."""
    rc, s, _, _ = await _launched_with(tmp_path, "copycat", 200.0)
    assert rc == EXIT_INCOMPLETE and not s["complete"] and s["end_reason"] == "duration"
    assert any("two answers from one agent's process for one tick" in why for why in s["incomplete_because"])
    assert s["rejected_reasons"].get("command: its beacon does not carry the pose the world sent", 0) > 0


@pytest.mark.long
async def test_a_forged_scenario_is_ignored_and_a_forged_world_stops_the_run_honestly(tmp_path, pg):
    """Agents without a scenario file ask the world for it. A rogue queryable answers with a
    forged scenario (no selfishness, no boundary): the agents take only the answer of the
    run's world (the Zenoh id of its token) and fly the true mission."""
    import zenoh

    spec = MissionSpec(seed=6, duration_s=30.0, stop_coverage=None)
    forged = json.dumps(spec.to_dict() | {"params": spec.params.to_dict() | {"k_s": 0.0, "boundary": False}})
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        rogue = Rogue(zenoh_config(connect=[ep]), run.run_id)
        try:
            key = f"antiflock/{run.run_id}/world/scenario"
            rogue._decl.append(rogue.session.declare_queryable(
                key, lambda q: q.reply(key, forged.encode(), encoding=zenoh.Encoding("application/json"))))
            for i in range(spec.uavs):
                run.start_agent(i, 3000, False)
            run.start_world()
            assert await run.wait_world(120) == 0
        finally:
            rogue.close()
    assert (run.out / "trajectory.csv").read_text() == (_inproc(spec, tmp_path / "i") / "trajectory.csv").read_text()
    log = run.child("agent-0").log_path.read_text()
    assert "which is not the run's world" in log

    # the rogue also claims to be the world: a world of the run does not start beside it, and
    # no agent takes a scenario from a world it cannot single out (without authentication this
    # is all a run can do; a secure run does not let the rogue declare the token)
    run2 = Run(tmp_path, spec, pg, ep, name="two")
    rogue = Rogue(zenoh_config(connect=[ep]), run2.run_id)
    try:
        rogue._tokens.append(rogue.session.liveliness().declare_token(f"antiflock/{run2.run_id}/alive/world/{FAKE}"))
        rogue.wait(rogue.world_zid)
        world = run2.start_world()
        agent = run2.start_agent(0, 3000, False, "--world-timeout", "3")
        async with asyncio.timeout(60):
            assert await exit_of(world) == 5
            assert await exit_of(agent) in (1, 2)
    finally:
        rogue.close()
    assert f"already has a live world ({FAKE})" in world.log_path.read_text()
    assert not (run2.out / "trajectory.csv").exists()
    text = agent.log_path.read_text()
    assert "Traceback" not in text and ("no world of run" in text or "two processes claim" in text)


@pytest.mark.long
async def test_a_second_agent_or_world_for_a_live_run_is_refused_and_never_merged(tmp_path, pg):
    spec = MissionSpec(seed=7, duration_s=300.0, stop_coverage=None)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(20)
            dup = run.start_agent(3, name="agent-3-again")
            assert await exit_of(dup) == 5
            second_out = tmp_path / "second"
            second = run.pg.start("second-world", [sys.executable, "-m", "deploy.cli", "world", "--scenario",
                                                   str(run.scenario), "--run-id", run.run_id, "--out",
                                                   str(second_out), "--connect", ep])
            assert await exit_of(second) == 5
            assert await run.wait_world(120) == 0
    assert "already flown by another live process" in dup.log_path.read_text()
    assert "already has a live world" in second.log_path.read_text()
    assert not (second_out / "trajectory.csv").exists()  # it wrote nothing
    events = {e["event"] for e in run.events()}
    assert {"duplicate_agent_refused", "duplicate_world_refused"} <= events
    s = run.summary()
    assert s["complete"] and s["uavs_failed"] == 0
    assert (run.out / "trajectory.csv").read_text() == (_inproc(spec, tmp_path / "i") / "trajectory.csv").read_text()


async def test_fake_tokens_for_every_agent_do_not_make_a_mission_fly_without_agents(tmp_path, pg):
    """Tokens a rogue declares for every UAV id, with no agent behind them: the world binds
    them (nothing tells a token from a token without authentication), but nobody answers its
    ticks. The run does not pass for a mission flown: not complete, exit 3."""
    spec = MissionSpec(seed=8, duration_s=4.0, stop_coverage=None, deadline_s=0.3)
    async with asyncio.timeout(120):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        rogue = Rogue(zenoh_config(connect=[ep]), run.run_id)
        try:
            for i in range(spec.uavs):
                rogue._tokens.append(rogue.session.liveliness().declare_token(
                    f"antiflock/{run.run_id}/alive/agent/{i}/{i + 1:032x}"))
            run.start_world()
            assert await run.wait_world(100) == EXIT_INCOMPLETE
        finally:
            rogue.close()
    s = run.summary()
    assert not s["complete"] and any("lockstep ticks missed" in why for why in s["incomplete_because"])


@pytest.mark.long
async def test_a_flood_of_large_junk_does_not_stall_the_router_or_the_world(tmp_path):
    """200 KB junk payloads at 20/s on keys the world and the agents subscribe to, during a
    whole run: it completes exactly as without them. (The embedded router keeps Zenoh's own
    thread pools; with every pool handed over to one — ZENOH_RUNTIME as the other processes
    have it — this test fails: the router freezes and the run ends with every UAV lost.)"""
    rc, s, out, rogue = await _launched_with(tmp_path, "flood", 300.0)
    assert rogue.sent >= 20
    assert rc == 0 and s["complete"], s.get("incomplete_because")
    assert sum(s["deadline_misses"].values()) == 0 and s["late_commands"] == 0
    _same_run(out, _inproc(load_scenario(tmp_path / "s.toml").spec, tmp_path / "inproc"))


@pytest.mark.long
async def test_live_fuzz_of_every_key_changes_nothing_and_the_worlds_memory_stays_bounded(tmp_path):
    """10,000 malformed payloads (1 % of them 100 KB to 1 MB) on every key the world and the
    agents subscribe to, for UAV ids that fly and ids that do not, during a run."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    rss: list[int] = []
    with cli_child(_run_argv(scenario, out), leftovers_of=str(out)) as proc:
        async with asyncio.timeout(240):
            run_id, ep = launcher_ready(proc, 60)
            rogue = Rogue(zenoh_config(connect=[ep]), run_id)
            stop = threading.Event()
            worker = threading.Thread(target=rogue.fuzz, args=(stop,), daemon=True)
            try:
                worker.start()
                await asyncio.to_thread(rogue.wait, rogue.world_zid)  # the world process is up
                world = next(p for p in leftover_pids(str(out)) if b" world " in Path(f"/proc/{p}/cmdline").read_bytes()
                             .replace(b"\0", b" "))
                while proc.poll() is None:  # the world's resident memory, sampled while the run lasts
                    with contextlib.suppress(OSError):
                        status = Path(f"/proc/{world}/status").read_text()
                        # an exited world not yet reaped (a zombie) has no VmRSS line
                        rss += [int(x.split()[1]) for x in status.splitlines() if x.startswith("VmRSS")]
                    await asyncio.sleep(0.2)  # a sampling period, not a readiness wait
                rc = proc.wait()
            finally:
                stop.set()
                await asyncio.to_thread(worker.join, 30)
                rogue.close()
    assert rogue.sent >= 10_000
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["complete"], s.get("incomplete_because")
    _same_run(out, _inproc(load_scenario(scenario).spec, tmp_path / "inproc"))
    assert s["messages_rejected"] > 1000 and len(s["rejected_reasons"]) <= 49
    assert rss, "the world's memory was never sampled"
    assert max(rss) - rss[0] < 150_000, (rss[0], max(rss))  # kB: bounded queues, nothing stored


def test_the_rogue_forges_messages_of_the_schema_in_use():
    """Forgeries of another schema version are all rejected for that one reason, and the
    barrage's checks of every other reason (make test-long) would fail for it."""
    assert V == SCHEMA_VERSION


def test_rogue_module_has_no_antiflock_imports():
    """The rogue is an outsider: only zenoh and msgpack (and the standard library)."""
    text = (Path(__file__).parent / "rogue.py").read_text()
    assert "antiflock_agents" not in text and "sim_world" not in text and "from deploy" not in text
    assert subprocess.run([sys.executable, "-c", "import ast,sys; ast.parse(open(sys.argv[1]).read())",
                           str(Path(__file__).parent / "rogue.py")]).returncode == 0


async def test_a_fake_supervisor_that_answers_ok_without_killing_leaves_the_run_incomplete(tmp_path, pg):
    """A plain client that declares a supervisor token of its own and answers every request
    "done" at once, doing nothing: the world cannot tell its reply from a real one without
    authentication, but a killed agent whose process keeps its token is no kill — the UAV is
    lost as scripted and the run says the failure did not happen (not complete, exit 3)."""
    import msgpack
    import zenoh

    from antiflock_agents.mission import Event

    spec = MissionSpec(uavs=3, seed=4, duration_s=20.0, stop_coverage=None, events=(Event(2.0, "kill", uav=2),))
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        rogue = Rogue(zenoh_config(connect=[ep]), run.run_id)
        zid = str(rogue.session.info.zid())

        def answer(sample: zenoh.Sample) -> None:
            req = msgpack.unpackb(sample.payload.to_bytes())
            rogue.put("supervisor/reply", msgpack.packb([V, "supr", req[2], True, "done", "evil", zid]))

        try:
            rogue._tokens.append(rogue.session.liveliness().declare_token(f"{rogue.base}/alive/supervisor/evil/{zid}"))
            rogue._decl.append(rogue.session.declare_subscriber(f"{rogue.base}/supervisor/request", answer))
            run.start_all()
            assert await run.wait_world(140) == EXIT_INCOMPLETE
            assert await exit_of(run.child("agent-2"), 30) == 0  # nobody killed it: it left when the run ended
        finally:
            rogue.close()
    s = run.summary()
    assert not s["complete"] and s["uavs_failed"] == 1
    assert any("kept its liveliness token" in why for why in s["incomplete_because"]), s["incomplete_because"]


async def test_a_supervisor_that_leaves_while_asked_ends_the_run_at_once(tmp_path, pg):
    """The only supervisor's token vanishes while the world waits for its answer (a host
    SIGKILLed): nobody is left to answer, and the run ends honestly (injection_failed, not
    complete) without waiting out the answer's timeout."""

    from antiflock_agents.mission import Event

    spec = MissionSpec(uavs=3, seed=4, duration_s=20.0, stop_coverage=None, events=(Event(2.0, "kill", uav=2),))
    asked = threading.Event()
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        rogue = Rogue(zenoh_config(connect=[ep]), run.run_id)
        try:
            token = rogue.session.liveliness().declare_token(
                f"{rogue.base}/alive/supervisor/gone/{rogue.session.info.zid()}")
            rogue._decl.append(rogue.session.declare_subscriber(f"{rogue.base}/supervisor/request",
                                                                lambda _s: asked.set()))
            run.start_all()
            assert await asyncio.to_thread(asked.wait, 100)
            token.undeclare()  # as a SIGKILLed host's token goes
            assert await run.wait_world(100) == EXIT_INCOMPLETE
        finally:
            rogue.close()
    s = run.summary()
    assert s["end_reason"] == "injection_failed" and not s["complete"]
    assert any("no supervisor is left" in why for why in s["incomplete_because"] + [str(s.get("end_detail"))]), s
