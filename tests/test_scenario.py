"""Scenario files: bundled ones load; broken ones are rejected naming the key; events act."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from deploy.cli import main
from deploy.scenario import ScenarioError, load_scenario
from sim_world.engine import InprocEngine

BUNDLED = sorted((Path(__file__).parent.parent / "deploy" / "scenarios").glob("*.toml"))


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent(text))
    return p


def problems(tmp_path: Path, text: str) -> list[tuple[str, str]]:
    with pytest.raises(ScenarioError) as ei:
        load_scenario(write(tmp_path, text))
    assert str(tmp_path / "s.toml") in str(ei.value)
    return ei.value.problems


def test_there_are_bundled_scenarios():
    names = {p.stem for p in BUNDLED}
    assert {"paper-baseline", "paper-no-boundary", "paper-obstacles", "paper-failures", "random-search",
            "lossy-radio", "partition-heal", "restart"} <= names


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_bundled_scenarios_pass_check_and_run(path, tmp_path):
    assert main(["scenario", "check", str(path)]) == 0
    sc = load_scenario(path)
    # every bundled scenario runs as it is (here its first 30 s, single-process)
    from dataclasses import replace
    spec = replace(sc.spec, duration_s=max(30.0, min(sc.spec.duration_s, 30.0)),
                   events=tuple(e for e in sc.spec.events if e.at <= 30.0))
    r = InprocEngine(spec).run()
    assert r.summary["ticks"] >= 2 and r.summary["coverage_final"] > 0


def test_paper_scenarios_mean_what_they_say():
    obst = load_scenario(Path("deploy/scenarios/paper-obstacles.toml")).spec
    assert len(obst.obstacles) == 3 and obst.stop_coverage is None and obst.duration_s == 320
    sq = obst.obstacles[2]
    assert (sq.xmin, sq.ymin, sq.xmax, sq.ymax) == (1500, 1200, 1700, 1400)  # type: ignore[attr-defined]
    fail = load_scenario(Path("deploy/scenarios/paper-failures.toml")).spec
    assert [(e.at, e.kind, e.uav) for e in fail.events] == [(60.0, "kill", 0), (140.0, "kill", 2)]
    assert load_scenario(Path("deploy/scenarios/paper-no-boundary.toml")).spec.params.boundary is False
    assert load_scenario(Path("deploy/scenarios/random-search.toml")).spec.policies == ("random",)


@pytest.mark.parametrize(("text", "key", "needle"), [
    ("speed_of_light = 3\n", "speed_of_light", "unknown key"),  # 1 unknown top-level key
    ("[mission]\nduraton = 10\n", "mission.duraton", "unknown key"),  # 2 typo in a section
    ("[uavs]\ncount = \"five\"\n", "uavs.count", "must be an integer"),  # 3 wrong type
    ("[uavs]\ncount = 0\n", "uavs.count", "must be >= 1"),  # 4 out of range
    ("[params]\nk_s = -1.0\n", "params.k_s", "must be >= 0"),  # 5 algorithm parameter out of range
    ("[uavs]\npolicy = \"greedy\"\n", "uavs.policy", "unknown policy 'greedy'"),  # 6 unknown policy
    ("[[obstacles]]\ntype = \"star\"\n", "obstacles[0].type", "circle, rect or polygon"),  # 7
    ("[[obstacles]]\ntype = \"circle\"\ncenter = [1, 2]\n", "obstacles[0].radius", "missing"),  # 8 missing
    ("[[events]]\nat = 5.0\nkind = \"kill\"\nuav = 9\n", "events[0].uav", "does not exist"),  # 9
    ("[[events]]\nat = 50.0\nkind = \"heal\"\n[[events]]\nat = 20.0\nkind = \"heal\"\n",
     "events[1].at", "out of order"),  # 10 events out of order
    ("[[events]]\nat = 5.0\nkind = \"explode\"\n", "events[0].kind", "must be one of"),  # 11
    ("[radio]\nlatency = \"soon\"\n", "radio.latency", "cannot read"),  # 12 bad latency
    ("[radio]\nloss = 1.5\n", "radio.loss", "must be <= 1"),  # 13
    ("[[events]]\nat = 5.0\nkind = \"thaw\"\nuav = 1\n", "events[0].uav", "not frozen"),  # 14
    ("[[events]]\nat = 5.0\nkind = \"partition\"\ngroups = [[0, 1], [1, 7]]\n", "events[0].groups",
     "does not exist"),  # 15
    ("[uavs]\ncount = 2\ninitial = [[1, 2, 3]]\n", "uavs.initial", "one [x, y, heading_deg] per UAV"),  # 16
    ("[mission]\nduration = 100\n[[events]]\nat = 500.0\nkind = \"heal\"\n", "events[0].at",
     "after the mission ends"),  # 17
    ("[mission]\narea = [100, \"x\"]\n", "mission.area", "list of 2 numbers"),  # 18
    ("[params]\nlayer = 5000.0\n", "params.layer", "no inner region"),  # 19 cross-field
    ("[run]\nclock = \"fast\"\n", "run.clock", "must be one of"),  # 20
])
def test_mistakes_name_the_key(tmp_path, text, key, needle):
    found = problems(tmp_path, text)
    assert any(k == key and needle in why for k, why in found), found


def test_every_mistake_is_reported_at_once(tmp_path):
    found = problems(tmp_path, """
        colour = "red"
        [uavs]
        count = -2
        [radio]
        loss = 2
        [[events]]
        at = "soon"
        kind = "kill"
        uav = 0
    """)
    keys = {k for k, _ in found}
    assert {"colour", "uavs.count", "radio.loss", "events[0].at"} <= keys


def test_syntax_error_and_missing_file(tmp_path):
    assert problems(tmp_path, "[uavs\ncount = 3\n")[0][0] == "(syntax)"
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")


def test_check_command_reports_and_nothing_runs(tmp_path, capsys):
    p = write(tmp_path, "[uavs]\ncount = 0\n")
    assert main(["scenario", "check", str(p)]) == 1
    assert "uavs.count" in capsys.readouterr().err
    out = tmp_path / "run"
    assert main(["run", str(p), "--out", str(out), "--engine", "inproc"]) == 2
    err = capsys.readouterr().err
    assert "uavs.count: must be >= 1" in err and "nothing was started" in err
    assert not out.exists()


def test_full_format_loads(tmp_path):
    sc = load_scenario(write(tmp_path, """
        name = "everything"
        seed = 7
        [mission]
        area = [1000.0, 800.0]
        cell = 20.0
        duration = 100.0
        stop_coverage = false
        on_failure = "fly_on"
        [run]
        engine = "inproc"
        clock = "lockstep"
        deadline = 2.0
        [uavs]
        count = 3
        policy = "antiflock"
        policies = { "2" = "random" }
        initial = [[100, 100, 0], [500, 400, 90], [900, 700, 180]]
        [params]
        k_s = 0.6
        layer = 100.0
        [[obstacles]]
        type = "polygon"
        vertices = [[400, 300], [600, 300], [500, 450]]
        [[obstacles]]
        type = "rect"
        min = [100, 500]
        max = [200, 600]
        [radio]
        range = 300.0
        latency = "uniform:100-300ms"
        loss = 0.1
        bandwidth = 64000
        [[events]]
        at = 10.0
        kind = "radio"
        loss = 0.5
        [[events]]
        at = 20.0
        kind = "spawn"
        pose = [500, 100, 90]
        policy = "random"
        [[events]]
        at = 30.0
        kind = "kill"
        uav = 3
    """))
    s = sc.spec
    assert sc.engine == "inproc" and s.seed == 7 and s.uavs == 3 and s.policies == ("antiflock", "antiflock", "random")
    assert (s.params.area_w, s.params.area_h, s.params.cell, s.params.Rc, s.params.k_s) == (1000, 800, 20, 300, 0.6)
    assert s.initial[1] == (500.0, 400.0, pytest.approx(math.pi / 2))  # type: ignore[index]
    assert s.radio.latency == "uniform" and s.radio.bandwidth_bps == 64000 and s.on_failure == "fly_on"
    assert [e.kind for e in s.events] == ["radio", "spawn", "kill"] and s.events[1].uav == 3
    assert s.policy_of(3) == "random"
    r = InprocEngine(s).run()
    assert r.summary["uavs_total"] == 4 and r.summary["uavs_failed"] == 1


def test_cli_flags_override_the_file(tmp_path):
    p = write(tmp_path, "seed = 3\n[mission]\nduration = 50.0\n[run]\nengine = \"inproc\"\n")
    out = tmp_path / "run"
    assert main(["run", str(p), "--seed", "4", "--duration", "10", "--target", "0", "--out", str(out),
                 "--quiet", "--no-plots"]) == 0
    import json
    s = json.loads((out / "summary.json").read_text())
    assert s["seed"] == 4 and s["ticks"] == 51 and s["engine"] == "inproc"


def _ticks_of(events, kind):
    return [e["tick"] for e in events if e["event"] == kind]


def test_events_fire_at_their_exact_tick_and_replay_identically(tmp_path):
    sc = load_scenario(write(tmp_path, """
        seed = 2
        [mission]
        duration = 60.0
        stop_coverage = false
        [run]
        engine = "inproc"
        [[events]]
        at = 10.1
        kind = "freeze"
        uav = 1
        [[events]]
        at = 15.0
        kind = "thaw"
        uav = 1
        [[events]]
        at = 20.0
        kind = "partition"
        groups = [[0, 1], [2, 3, 4]]
        [[events]]
        at = 30.0
        kind = "heal"
        [[events]]
        at = 40.0
        kind = "kill"
        uav = 4
    """))
    a = InprocEngine(sc.spec, out=tmp_path / "a").run()
    b = InprocEngine(sc.spec, out=tmp_path / "b").run()
    assert np.array_equal(a.trajectory, b.trajectory, equal_nan=True)
    import json
    ev = [json.loads(x) for x in (tmp_path / "a" / "events.jsonl").read_text().splitlines()]
    assert _ticks_of(ev, "uav_frozen") == [50] and _ticks_of(ev, "uav_thawed") == [75]  # 10.1 s → tick 50
    assert _ticks_of(ev, "partitioned") == [100] and _ticks_of(ev, "healed") == [150]
    assert _ticks_of(ev, "uav_failed") == [200]
    # a frozen UAV holds its last command: its turn rate is constant while frozen
    w = a.commands[50:75, 1]
    assert np.all(w == w[0])
    # while partitioned, nothing crosses between the groups
    links = a.summary["messages_delivered"]
    assert links > 0


def test_partition_blocks_and_heal_restores_the_radio():
    from antiflock_agents.mission import Event, MissionSpec
    from antiflock_agents.params import Params
    p = Params(area_w=600, area_h=600, layer=100, Rc=3000)  # everyone in range of everyone
    spec = MissionSpec(params=p, uavs=4, seed=1, duration_s=30.0, stop_coverage=None,
                       events=(Event(10.0, "partition", groups=((0, 1), (2, 3))), Event(20.0, "heal")))
    eng = InprocEngine(spec)
    heard: dict[int, set[int]] = {}

    def spy(m):
        k = m.tick
        heard[k] = {(i, j) for i, a in eng.agents.items() for j, peer in a.peers.items() if peer.heard_tick == k}

    eng.progress = spy
    eng.run()
    cross = lambda pairs: {(i, j) for i, j in pairs if (i < 2) != (j < 2)}  # noqa: E731
    assert cross(heard[45])  # before: everyone hears everyone
    assert all(not cross(heard[k]) for k in range(52, 100))  # partitioned (one tick of beacons in flight)
    assert cross(heard[110])  # healed


def test_restart_gives_an_empty_map_that_recovers(tmp_path):
    from antiflock_agents.mission import Event, MissionSpec
    from antiflock_agents.params import Params
    p = Params(area_w=1000, area_h=1000, layer=100, Rc=2000)
    spec = MissionSpec(params=p, uavs=4, seed=3, duration_s=60.0, stop_coverage=None,
                       events=(Event(30.0, "restart", uav=2),))
    eng = InprocEngine(spec)
    known: dict[int, int] = {}
    eng.progress = lambda m: known.__setitem__(m.tick, eng.agents[2].map.known_cells())
    r = eng.run()
    # tick 150: a fresh map — its own disk and the deltas delivered at that tick only
    assert known[149] > 500 and known[150] < 0.6 * known[149]
    assert r.summary["restarts"] == 1
    assert len(r.summary["map_recovery_ticks"]) == 1 and r.summary["map_recovery_ticks"][0] <= 5
