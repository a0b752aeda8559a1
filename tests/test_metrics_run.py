"""The per-run metrics of docs/outputs.md on hand-built situations: neighbour-pose age (the
core's histogram, the swarm's summary), map staleness against ground truth, duplicated
coverage; the single-process engine's values; hostile final reports at the world."""

from __future__ import annotations

import asyncio
import itertools
import threading

import msgpack
import numpy as np
import pytest

from antiflock_agents.core import AgentCore, Pose
from antiflock_agents.errors import ConfigError, ProtocolError
from antiflock_agents.geometry import Grid, Rect
from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from antiflock_agents.wire import AGE_OVERFLOW, SCHEMA_VERSION, ReportMsg, decode_report, encode
from sim_world.engine import InprocEngine
from sim_world.metrics import STALENESS_BINS, GroundTruth, nearest_rank, neighbour_age_summary

P = Params(area_w=1000.0, area_h=1000.0, layer=100.0)  # 40 × 40 cells of 25 m, Rs = 150 m
ZID = "0123456789abcdef"


def _truth(params: Params = P, n: int = 2, obstacles=()) -> GroundTruth:
    return GroundTruth(params, Grid.from_params(params), obstacles, n)


def _disk(g: GroundTruth, x: float, y: float) -> set[int]:
    return {int(c) for c in g.grid.disk_indices(x, y, g.params.Rs) if g.coverable[c]}


def _step(g: GroundTruth, k: int, poses: list[tuple[float, float]], alive=None) -> None:
    x = np.array([p[0] for p in poses])
    y = np.array([p[1] for p in poses])
    g.update(k, x, y, np.ones(len(poses), bool) if alive is None else np.array(alive))


# -- duplicated coverage ---------------------------------------------------------------------


def test_a_uav_entering_cells_another_sensed_within_the_window_duplicates_them():
    g = _truth(P.replace(duplicate_window=0.2))  # one tick
    d = len(_disk(g, 300, 500))
    _step(g, 0, [(300, 500), (700, 500)])  # disjoint disks: 2d entries, none duplicated
    assert (g.coverage_entries, g.duplicated_entries) == (2 * d, 0)
    _step(g, 1, [(300, 500), (300, 500)])  # UAV 1 jumps onto UAV 0's disk; UAV 0 enters nothing
    assert (g.coverage_entries, g.duplicated_entries) == (3 * d, d)
    assert g.run_metrics()["duplicated_coverage"] == pytest.approx(1 / 3)
    assert g.run_metrics()["duplicate_window_s"] == 0.2


@pytest.mark.parametrize("window_s, duplicated", [(1.0, False), (1.2, True)])
def test_sensing_older_than_the_window_is_not_duplicated(window_s, duplicated):
    g = _truth(P.replace(duplicate_window=window_s))  # 5 or 6 ticks
    a, far = (300, 500), (700, 500)  # 400 m apart: disjoint disks (Rs = 150 m)
    d = len(_disk(g, *a))
    assert not _disk(g, *a) & _disk(g, *far)
    _step(g, 0, [a, far])
    for k in range(1, 6):  # UAV 0 goes far away (disjoint disks again), UAV 1 stays
        _step(g, k, [(1000, 1000), far])
    before = g.duplicated_entries
    _step(g, 6, [(1000, 1000), a])  # UAV 1 enters the disk UAV 0 sensed last at tick 0
    assert g.duplicated_entries - before == (d if duplicated else 0)


@pytest.mark.parametrize("window_s, duplicated", [(0.2, False), (0.4, True)])
def test_a_uav_back_over_its_own_recent_trail_duplicates_it(window_s, duplicated):
    g = _truth(P.replace(duplicate_window=window_s), n=1)
    d = len(_disk(g, 300, 300))
    for k, pose in enumerate([(300, 300), (700, 700), (300, 300)]):
        _step(g, k, [pose])
    assert g.coverage_entries == 3 * d
    assert g.duplicated_entries == (d if duplicated else 0)  # sensed 2 ticks before: within 0.4 s, not 0.2 s


def test_two_uavs_entering_a_cell_at_once_duplicate_one_of_the_two_entries():
    g = _truth()
    d = len(_disk(g, 500, 500))
    _step(g, 0, [(500, 500), (500, 500)])
    assert (g.coverage_entries, g.duplicated_entries) == (2 * d, d)
    _step(g, 1, [(500, 500), (500, 500)])  # nothing enters: both stay
    assert (g.coverage_entries, g.duplicated_entries) == (2 * d, d)


def test_entries_are_the_disk_cells_not_under_the_previous_disk():
    """Small random moves, at the edges too, spawned UAVs and a UAV that stops and flies
    again: entries are exactly the set differences of Grid.disk_indices (with the window at 0,
    only simultaneous entries are duplicates, here none: the UAVs are far apart)."""
    rng = np.random.default_rng(4)
    g = _truth(P.replace(duplicate_window=0.0), n=2, obstacles=(Rect(400, 400, 600, 600),))
    x = np.array([50.0, 900.0])
    y = np.array([50.0, 900.0])
    prev: list[set[int] | None] = [None, None]
    expected = 0
    for k in range(200):
        alive = np.array([True, k % 50 < 40] + ([True] if x.size == 3 else []))
        if k == 100:  # a spawn
            x, y, prev = np.append(x, 500.0), np.append(y, 100.0), [*prev, None]
            g.resize(3)
            alive = np.append(alive, True)
        for i in range(x.size):
            if alive[i]:
                now = _disk(g, float(x[i]), float(y[i]))
                expected += len(now - (prev[i] or set()))
                prev[i] = now
            else:
                prev[i] = None
        g.update(k, x, y, alive)
        assert g.coverage_entries == expected, k
        x = np.clip(x + rng.normal(0, 6, x.size), -30, 1030)
        y = np.clip(y + rng.normal(0, 6, y.size), -30, 1030)
    assert g.duplicated_entries == 0 and expected > 500


def test_a_cell_exactly_rs_from_the_previous_pose_was_not_under_its_disk():
    """Poses on cell centres: some cells lie exactly Rs (6 cells) from the previous pose,
    outside its disk (strictly within, eq. 2), and enter the next one."""
    g = _truth(n=1)
    poses = [(512.5, 512.5), (537.5, 512.5), (537.5, 562.5), (462.5, 462.5)]
    expected, prev = 0, set()
    for k, (x, y) in enumerate(poses):
        now = _disk(g, x, y)
        expected += len(now - prev)
        prev = now
        _step(g, k, [(x, y)])
        assert g.coverage_entries == expected, k


def test_a_disks_cells_come_in_ascending_order():
    """What the entries' search relies on (GroundTruth._duplicates)."""
    g = Grid.from_params(P)
    rng = np.random.default_rng(0)
    for x, y in rng.uniform(-200, 1200, (300, 2)):
        d = g.disk_indices(float(x), float(y), P.Rs)
        assert (np.diff(d) > 0).all()


def test_cells_inside_obstacles_are_never_entries():
    g = _truth(obstacles=(Rect(0, 0, 1000, 1000),), n=1)
    _step(g, 0, [(500, 500)])
    assert g.coverage_entries == 0 and g.run_metrics()["duplicated_coverage"] is None
    assert g.n_sensed == len(g.grid.disk_indices(500, 500, P.Rs))  # but they are sensed


def test_the_duplicate_window_is_a_checked_parameter():
    with pytest.raises(ConfigError, match="duplicate_window"):
        Params(duplicate_window=-1.0)
    with pytest.raises(ConfigError, match="duplicate_window"):
        Params(duplicate_window=float("nan"))
    assert Params().duplicate_window == 60.0


# -- map staleness ------------------------------------------------------------------------------


def test_staleness_is_the_sensed_cells_less_the_known_ones():
    g = _truth()
    _step(g, 0, [(300, 500), (700, 500)])
    d = g.n_sensed // 2
    g.map_staleness([d, 0])  # UAV 0 knows its own disk, UAV 1 nothing yet
    assert (g.staleness_cells, g.staleness_samples) == (d + 2 * d, 2)
    m = g.run_metrics()
    assert m["map_staleness_cells_mean"] == 1.5 * d
    assert m["map_staleness_mean"] == 1.5 * d / g.grid.size
    g.map_staleness([g.n_sensed + 5])  # a claim beyond what was sensed: counted as 0, and counted
    assert g.staleness_clamped == 1 and g.staleness_cells == 3 * d and g.staleness_samples == 3


def test_staleness_p99_by_nearest_rank_in_thousandths_of_the_cells():
    g = _truth(n=1)
    _step(g, 0, [(500, 500)])
    n = g.n_sensed
    g.map_staleness([n] * 98 + [n - 16, 0])  # 98 × 0, then 16 and n cells unknown
    m = g.run_metrics()
    assert m["map_staleness_p99"] == (16 * STALENESS_BINS // g.grid.size + 1) / STALENESS_BINS
    g.map_staleness([0])  # now 2 of 101 samples are at or above 16 cells: p99 is the largest
    assert g.run_metrics()["map_staleness_p99"] == min(1.0, (n * STALENESS_BINS // g.grid.size + 1) / STALENESS_BINS)


def test_a_uav_that_never_hears_anyone_is_as_stale_as_the_others_sensing():
    """Radio range 1 m: every map holds its own sensing only, and the staleness of each
    answer is |⋃ maps| − |own map| (no obstacles: everything sensed is in some map)."""
    p = Params(area_w=2000.0, area_h=2000.0, Rc=1.0)
    eng = InprocEngine(MissionSpec(params=p, uavs=3, seed=2, duration_s=20.0, stop_coverage=None))
    expected = 0
    for k in range(eng.spec.max_ticks + 1):
        eng._tick(k)
        known = [a.map.stamps > 0 for a in eng.agents.values()]
        union = np.logical_or.reduce(known)
        assert np.array_equal(union, eng.truth.sensed)
        expected += sum(int(union.sum() - m.sum()) for m in known)
        assert all(not a.neighbours(k) for a in eng.agents.values())
    assert eng.truth.staleness_cells == expected > 0
    assert eng.truth.staleness_samples == 3 * (eng.spec.max_ticks + 1)


def test_an_agents_map_knows_only_sensed_cells_obstacle_cells_included():
    """The claim the staleness rests on, tick by tick in a connected swarm with obstacles: a
    map never knows a cell no UAV sensed — but it does know cells inside obstacles, which the
    coverage (``covered``) leaves out, so staleness counts against ``sensed``."""
    eng = InprocEngine(MissionSpec(uavs=5, seed=0, obstacles=PAPER_OBSTACLES, duration_s=40.0,
                                   stop_coverage=None))
    inside_known = 0
    for k in range(eng.spec.max_ticks + 1):
        eng._tick(k)
        for a in eng.agents.values():
            known = a.map.stamps > 0
            assert not (known & ~eng.truth.sensed).any(), k
            inside_known += int((known & ~eng.truth.coverable).sum())
    assert inside_known > 0
    assert eng.truth.staleness_clamped == 0


# -- neighbour-pose age -------------------------------------------------------------------------


def _pair(latency: int = 1, drop_every: int = 0, ticks: int = 30) -> tuple[AgentCore, AgentCore]:
    """Two cores 200 m apart (within Rc), beacons delivered ``latency`` ticks after they are
    sent; with ``drop_every`` > 0, UAV 1's beacons of ticks k ≡ 0 (mod drop_every) are lost."""
    g = Grid.from_params(P)
    cores = [AgentCore(i, P, g, (), "antiflock", 1) for i in range(2)]
    poses = [Pose(400.0, 500.0, 0.0), Pose(600.0, 500.0, np.pi)]
    sent: list[list] = [[], []]
    for k in range(ticks):
        for i, c in enumerate(cores):
            j = 1 - i
            inbox = [b for b in sent[j] if b.tick + latency == k and not (
                j == 1 and drop_every and b.tick % drop_every == 0)]
            _, b = c.step(k, poses[i], inbox)
            sent[i].append(b)
    return cores[0], cores[1]


def test_an_ideal_radio_gives_every_neighbour_pose_an_age_of_one_tick():
    a, b = _pair(ticks=30)
    for c in (a, b):
        assert c.stats.neighbour_ages[1] == 29 and sum(c.stats.neighbour_ages) == 29
        assert c.stats.neighbour_age_sum == 29
    s = neighbour_age_summary([(c.stats.neighbour_ages, c.stats.neighbour_age_sum) for c in (a, b)], P.T,
                              AGE_OVERFLOW)
    assert s["neighbour_age_ticks_mean"] == 1.0 and s["neighbour_age_ticks_p99"] == 1
    assert s["neighbour_age_s_mean"] == s["neighbour_age_s_p99"] == pytest.approx(0.2)
    assert s["neighbour_age_samples"] == 58 and s["neighbour_age_uavs"] == 2
    assert s["neighbour_age_ticks_hist"] == [0, 58]


def test_latency_and_loss_age_the_poses_acted_on():
    a, _ = _pair(latency=3, ticks=20)  # first heard at tick 3, then every tick a 3-tick-old pose
    assert a.stats.neighbour_ages[3] == 17 and sum(a.stats.neighbour_ages) == 17
    a, _ = _pair(drop_every=2, ticks=21)  # UAV 1's even beacons lost: heard at odd+1 ticks only
    # tick k (2 ≤ k ≤ 20): the newest beacon heard is of the last odd tick < k: age 1 (k even) or 2 (k odd)
    assert a.stats.neighbour_ages[1:3] == [10, 9] and a.stats.neighbour_age_sum == 10 + 18


def test_the_summary_adds_histograms_and_takes_the_nearest_rank():
    assert nearest_rank([0, 0, 0], 0.99) is None
    assert nearest_rank([0, 99, 1], 0.99) == 1 and nearest_rank([0, 98, 2], 0.99) == 2
    a = [0, 50, 30]
    b = [0, 40, 0, 0, 0, 0, 0, 0, 0, 0, 3]  # ages 1 and 10
    s = neighbour_age_summary([(a, 50 + 60), (b, 40 + 30)], 0.5, AGE_OVERFLOW)
    assert s["neighbour_age_samples"] == 123 and s["neighbour_age_ticks_mean"] == 180 / 123
    assert s["neighbour_age_ticks_p99"] == 10 and s["neighbour_age_s_p99"] == 5.0
    assert s["neighbour_age_ticks_hist"] == [0, 90, 30, 0, 0, 0, 0, 0, 0, 0, 3]
    over = [0] * AGE_OVERFLOW + [5]
    s = neighbour_age_summary([([0, 10], 10), (over, 5 * 1000)], 0.2, AGE_OVERFLOW)
    assert s["neighbour_age_ticks_p99"] is None and s["neighbour_age_overflow"] == 5  # p99 beyond the bins
    assert s["neighbour_age_ticks_mean"] == 5010 / 15  # the mean stays exact
    empty = neighbour_age_summary([], 0.2, AGE_OVERFLOW)
    assert empty["neighbour_age_ticks_mean"] is None and empty["neighbour_age_samples"] == 0


def test_a_connected_swarm_on_the_ideal_radio_acts_on_one_tick_old_poses():
    p = Params(area_w=600, area_h=600, layer=100, Rc=2000)
    r = InprocEngine(MissionSpec(params=p, uavs=4, seed=1, duration_s=10, stop_coverage=None)).run()
    s = r.summary
    ticks = s["ticks"]
    assert s["neighbour_age_samples"] == 4 * 3 * (ticks - 1)  # everyone hears everyone from tick 1 on
    assert s["neighbour_age_ticks_mean"] == 1.0 and s["neighbour_age_ticks_p99"] == 1
    assert s["neighbour_age_s_p99"] == pytest.approx(p.T) and s["neighbour_age_uavs"] == 4
    assert s["map_staleness_clamped"] == 0 and s["map_staleness_samples"] == 4 * ticks
    assert 0 < s["duplicated_coverage"] < 1  # four disks in a 600 m square overlap all the time


def test_the_engine_counts_no_neighbour_ages_of_a_killed_or_frozen_agent():
    """As in the distributed run, where only agents that report at the end are counted."""
    from antiflock_agents.mission import Event

    spec = MissionSpec(uavs=4, seed=1, duration_s=10.0, stop_coverage=None,
                       events=(Event(2.0, "kill", 1), Event(4.0, "freeze", 2)))
    eng = InprocEngine(spec)
    s = eng.run().summary
    assert s["neighbour_age_uavs"] == 2
    assert s["neighbour_age_samples"] == sum(sum(eng.agents[i].stats.neighbour_ages) for i in (0, 3))


# -- hostile final reports -------------------------------------------------------------------------


def _report(ages, age_sum, uav: int = 0) -> bytes:
    return msgpack.packb([SCHEMA_VERSION, "report", uav, 5, "00", b"", ZID, ages, age_sum], use_bin_type=True)


def test_a_report_round_trips_its_histogram():
    msg = ReportMsg(0, 5, "00", b"", ZID, (0, 7, 2), 11)
    assert decode_report(encode(msg), 0) == msg
    assert decode_report(_report([0] * AGE_OVERFLOW + [3], 10**6), 0).age_sum == 10**6  # overflow: ≥ 768


@pytest.mark.parametrize("ages, age_sum, reason", [
    ([0, float("nan")], 0, "report.ages"),
    ([0, "7"], 7, "report.ages"),
    ([0, -1], -1, "report.ages"),
    ([0, 1.0], 1, "report.ages"),
    ([0, True], 1, "report.ages"),
    ([0, 2**60], 2**60, "report.ages"),
    ([1] * (AGE_OVERFLOW + 2), 0, "report.ages"),
    ({"1": 3}, 3, "report.ages"),
    ("0,3", 3, "report.ages"),
    ([0, 3], 4, "report.age_sum"),  # not the histogram's sum
    ([0, 3], -3, "report.age_sum"),
    ([0, 3], 3.0, "report.age_sum"),
    ([0, 3], None, "report.age_sum"),
    ([0] * AGE_OVERFLOW + [2], 2 * AGE_OVERFLOW - 1, "report.age_sum"),  # less than its overflow bin holds
])
def test_a_hostile_histogram_in_a_report_is_refused_by_its_reason(ages, age_sum, reason):
    with pytest.raises(ProtocolError) as exc:
        decode_report(_report(ages, age_sum), 0)
    assert exc.value.reason.startswith(reason)


def test_the_world_counts_hostile_reports_and_sums_the_good_ones(tmp_path):
    """The world's report intake (no Zenoh: a queue fed by hand): junk histograms are
    rejected by reason, never raised; the good report's histogram reaches the summary."""
    from antiflock_agents.bus import Received
    from antiflock_agents.coverage import CoverageMap, encode_delta
    from sim_world.world import WorldSim
    from sim_world.world_proc import WorldConfig, _World

    class Bus:
        zid = "fedcba9876543210"

    spec = MissionSpec(uavs=2, seed=1, duration_s=1.0, stop_coverage=None)
    w = _World(spec, WorldConfig("r1", tmp_path, report_grace_s=5.0), Bus(), threading.Event())  # type: ignore[arg-type]
    w.sim = WorldSim(spec, None, "zenoh")
    zids = ["00000000000000a0", "00000000000000a1"]
    for i, z in enumerate(zids):
        w.roster.token(i, z, True, 0)
        w.roster[i].last_command_tick = 5
    m = CoverageMap(spec.params.nx, spec.params.ny)
    blob, digest = encode_delta(m.full(), m.nx, m.ny), m.digest()

    def report(uav: int, ages, age_sum) -> Received:
        return Received(w.keys.report(uav), msgpack.packb(
            [SCHEMA_VERSION, "report", uav, 5, digest, blob, zids[uav], ages, age_sum], use_bin_type=True))

    async def go() -> dict:
        for junk in (([float("nan")], 0), (["x"], 0), ([-4], 0), ([1] * 300, 0), ([1] * 100_000, 0), ([0, 2], 3),
                     ([0, 2], "2")):
            w.reports.offer(report(0, *junk))
        w.reports.offer(report(0, [0, 6, 1], 8))
        w.reports.offer(report(1, [0, 4], 4))
        return await w._take_reports({0, 1})

    maps = asyncio.run(go())
    assert sorted(maps) == [0, 1]
    reasons = w.rejected.as_dict()
    assert w.rejected.total == 7, reasons
    assert set(reasons) == {"report.ages: not an integer in [0, 9007199254740992]",
                            "report.ages: not a list of at most 257 counts",
                            "report: oversized",  # larger than any honest report: not even decoded
                            "report.age_sum: not the sum of its histogram's ages",
                            "report.age_sum: not an integer in [0, 9223372036854775808]"}, reasons
    s = w.extra()
    assert s["neighbour_age_uavs"] == 2 and s["neighbour_age_samples"] == 11
    assert s["neighbour_age_ticks_hist"] == [0, 10, 1] and s["neighbour_age_ticks_mean"] == 12 / 11


def test_recent_keeps_the_last_values_in_fixed_memory():
    from sim_world.metrics import Recent

    r = Recent(4)
    assert len(r) == 0 and r.values().size == 0
    for v in range(1, 4):
        r.add(float(v))
    assert sorted(r.values()) == [1.0, 2.0, 3.0]
    buf = r.values().base
    for v in range(4, 11):
        r.add(float(v))
    assert len(r) == 4 and sorted(r.values()) == [7.0, 8.0, 9.0, 10.0]
    assert r.values().base is buf  # the same buffer: nothing grows with the run


def test_a_world_without_history_keeps_only_the_last_tick_and_records_the_same():
    import tempfile
    from pathlib import Path

    from antiflock_agents.mission import MissionSpec
    from sim_world.engine import InprocEngine
    from sim_world.world import WorldSim

    spec = MissionSpec(uavs=3, seed=2, duration_s=20.0, stop_coverage=None)
    with tempfile.TemporaryDirectory() as d:
        eng = InprocEngine(spec)  # no recording of its own: its world is replaced
        eng.sim = WorldSim(spec, Path(d) / "b", "inproc", keep_history=False)
        eng.run()
        InprocEngine(spec, out=Path(d) / "a").run()
        assert len(eng.sim.trajectory) == 1 and len(eng.sim.commands) == 1
        assert (Path(d) / "a" / "trajectory.csv").read_text() == (Path(d) / "b" / "trajectory.csv").read_text()


def test_the_world_waits_for_final_reports_while_they_keep_coming_and_names_the_missing(tmp_path):
    """Reports arriving one after another, together longer than the grace, are all taken
    (each one extends the wait), each sent twice without a rejection; an agent that never
    reports is named in the summary."""
    from antiflock_agents.bus import Received
    from antiflock_agents.coverage import CoverageMap, encode_delta
    from sim_world.world import WorldSim
    from sim_world.world_proc import WorldConfig, _World

    class Bus:
        zid = "fedcba9876543210"

    spec = MissionSpec(uavs=5, seed=1, duration_s=1.0, stop_coverage=None)
    w = _World(spec, WorldConfig("r1", tmp_path, report_grace_s=0.5), Bus(), threading.Event())  # type: ignore[arg-type]
    w.sim = WorldSim(spec, None, "zenoh")
    zids = [f"00000000000000a{i}" for i in range(5)]
    for i, z in enumerate(zids):
        w.roster.token(i, z, True, 0)
        w.roster[i].last_command_tick = 5
    m = CoverageMap(spec.params.nx, spec.params.ny)
    blob, digest = encode_delta(m.full(), m.nx, m.ny), m.digest()

    async def go() -> dict:
        async def feed() -> None:
            for uav in range(4):  # 4 × 0.3 s: longer than the 0.5 s grace, never 0.5 s quiet
                await asyncio.sleep(0.3)
                rep = Received(w.keys.report(uav), msgpack.packb(
                    [SCHEMA_VERSION, "report", uav, 5, digest, blob, zids[uav], [0, 1], 1], use_bin_type=True))
                w.reports.offer(rep)
                w.reports.offer(rep)  # the same bytes again (a re-send, or a replay): nothing new

        async with asyncio.TaskGroup() as tg:
            tg.create_task(feed())
            return await w._take_reports(set(range(5)))

    maps = asyncio.run(go())
    assert sorted(maps) == [0, 1, 2, 3]
    assert w.extra()["reports_missing"] == [4]
    assert w.rejected.total == 0 and w.world.incidents == {}, w.rejected.as_dict()


def test_a_lingering_agent_answers_a_flood_of_ended_with_a_bounded_number_of_reports(monkeypatch):
    """After its final report an agent stays until its world's token goes, and sends the
    same report bytes again when its world says "ended" again: at most MAX_RESENDS times
    and at most every REPORT_RESEND_S, however many "ended" arrive. An "ended" naming
    another world is counted and not answered; the token going ends the wait at once."""
    import time

    from antiflock_agents import runtime as rt
    from antiflock_agents.bus import LivelinessChange, Received
    from antiflock_agents.wire import StatusMsg

    world, other = "fedcba9876543210", "0f0f0f0f0f0f0f0f"

    class Bus:
        zid = ZID

        def __init__(self) -> None:
            self.sent: list[tuple[float, str, bytes]] = []

        def put(self, key: str, payload: bytes, encoding: str) -> None:
            self.sent.append((time.monotonic(), key, payload))

    monkeypatch.setattr(rt, "REPORT_RESEND_S", 0.05)  # the bound's spacing, scaled down for the test
    spec = MissionSpec(uavs=2, seed=1, duration_s=1.0, stop_coverage=None)
    bus = Bus()

    async def go() -> tuple[rt._Agent, float]:
        agent = rt._Agent(rt.AgentConfig(0, "r1", None, world_grace_s=60.0), spec, bus)  # type: ignore[arg-type]
        agent.world, agent.final_report = world, b"the final report"
        ended = encode(StatusMsg("ended", 9, "duration", world))
        forged = encode(StatusMsg("ended", 9, "duration", other))
        stop = asyncio.Event()
        linger = asyncio.ensure_future(agent.linger(stop))

        async def flood() -> None:
            for _ in range(20):
                agent.control.offer(Received(agent.keys.world_status, ended))
            agent.control.offer(Received(agent.keys.world_status, forged))
            await asyncio.sleep(0.002)

        async with asyncio.timeout(30):
            while len(bus.sent) < rt.MAX_RESENDS:  # every allowed re-send …
                await flood()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.05 * 6:  # … and the flood goes on: no more
                await flood()
        assert not linger.done()  # a flood of "ended" does not end the wait: the world's token does
        agent.control.offer(LivelinessChange(agent.keys.world_alive(other), False))  # another world's token
        await asyncio.sleep(0.05)
        assert not linger.done()
        t1 = time.monotonic()
        agent.control.offer(LivelinessChange(agent.keys.world_alive(world), False))
        async with asyncio.timeout(5):
            await linger
        return agent, time.monotonic() - t1

    agent, after_token = asyncio.run(go())
    assert len(bus.sent) == rt.MAX_RESENDS
    assert {(key, payload) for _, key, payload in bus.sent} == {(agent.keys.report(0), b"the final report")}
    times = [t for t, _, _ in bus.sent]
    # 20 "ended" every 2 ms: without the spacing, re-sends would come ms apart (the stub's
    # clock is read after the agent's, so allow it 10 ms of delay)
    assert min(b - a for a, b in itertools.pairwise(times)) >= 0.04
    assert after_token < 1.0
    assert agent.rejected.as_dict().get("status: not from this agent's world", 0) > 0


@pytest.mark.parametrize("answers, lost", [
    # a query cut short by its timeout (a starved machine) names nobody lost; the next one decides
    ([("slow", []), ("fast", [0, 1, 2])], []),
    # one complete answer without UAV 1 is not enough: it must be missing again from the next
    ([("fast", [0, 2]), ("fast", [0, 1, 2])], []),
    ([("fast", [0, 2]), ("fast", [0, 2])], [1]),
], ids=["cut-short", "missing-once", "missing-twice"])
def test_after_a_stall_the_world_marks_lost_only_agents_two_complete_answers_miss(tmp_path, answers, lost):
    """After this world stalled (the router stayed), it asks the router which agents are
    there: an answer cut short by its timeout, or one that misses an agent once, loses
    nobody; two complete answers that miss the same agent lose it."""
    import time

    from sim_world.world import WorldSim
    from sim_world.world_proc import WorldConfig, _World

    spec = MissionSpec(uavs=3, seed=1, duration_s=1.0, stop_coverage=None)
    zids = [f"00000000000000a{i}" for i in range(3)]
    replies = list(answers)

    class Bus:
        zid = "fedcba9876543210"

        def connected(self) -> bool:
            return True

        def tokens(self, key: str, timeout_s: float) -> list[str]:
            speed, uavs = replies.pop(0) if replies else answers[-1]
            if speed == "slow":
                time.sleep(timeout_s)  # the query ran out its timeout
            return [w.keys.agent_alive(i, zids[i]) for i in uavs]

    w = _World(spec, WorldConfig("r1", tmp_path, settle_s=5.0), Bus(), threading.Event())  # type: ignore[arg-type]
    w.sim = WorldSim(spec, None, "zenoh")
    for i, z in enumerate(zids):
        w.roster.token(i, z, True, 0)
    w.link_lost = True
    asyncio.run(w._recover())
    assert not w.link_lost
    assert sorted(i for i, v in w.roster.views.items() if v.state != "active") == lost


def test_a_realtime_tick_stops_taking_answers_early_enough_for_the_world_to_end_it():
    """The world ends a realtime tick (radio, kinematics, recording) inside its period, so
    the next tick starts on time: answers are taken until the period's end less the work
    and lateness of the last ticks, but never less than three quarters of the period."""
    from sim_world.world_proc import RT_WORK_DECAY, RT_WORK_SHARE, RT_WORK_SLACK_S, RealtimeMargin

    due, period = 100.0, 0.2
    m = RealtimeMargin(period)
    assert m.close(due) == pytest.approx(due + period - RT_WORK_SLACK_S)  # the first tick
    m.observe(0.010, 0.0)  # a busier tick counts at once
    assert m.close(due) == pytest.approx(due + period - 0.010 - RT_WORK_SLACK_S)
    m.observe(0.002, 0.004)  # then it is forgotten slowly; a late start adds its lateness
    assert m.margin == pytest.approx(0.010 * RT_WORK_DECAY + 0.004 + RT_WORK_SLACK_S)
    m.observe(5.0, 5.0)  # a stall: the agents keep three quarters of the period
    assert m.close(due) == pytest.approx(due + (1 - RT_WORK_SHARE) * period)
    fast = RealtimeMargin(period / 4)  # at 4× speed too
    fast.observe(1.0, 0.0)
    assert due < fast.close(due) < due + period / 4
    neg = RealtimeMargin(period)
    neg.observe(-1.0, -1.0)  # a clock read twice, early: nothing learnt
    assert neg.margin == pytest.approx(RT_WORK_SLACK_S)


def test_the_realtime_margin_does_not_ratchet_on_a_lateness_it_cannot_remove():
    """A starved machine starts every tick a little late whatever the margin: the margin
    then stays at that lateness plus the work, instead of growing by it every tick."""
    from sim_world.world_proc import RT_WORK_SHARE, RT_WORK_SLACK_S, RealtimeMargin

    m = RealtimeMargin(0.2)
    rng = np.random.default_rng(5)
    for _ in range(5000):
        m.observe(float(rng.uniform(0.001, 0.006)), float(rng.uniform(0.0, 0.003)))
        assert m.margin <= 0.006 + 0.003 + RT_WORK_SLACK_S
    for _ in range(600):  # a calm machine: it comes back down to the work alone
        m.observe(0.002, 0.0)
    assert m.margin == pytest.approx(0.002 + RT_WORK_SLACK_S, abs=1e-6)
    m.observe(10.0, 10.0)  # a 10 s stall is remembered as no more than the cap
    for _ in range(100):  # 20 s of wall time at speed 1 (uncapped, it would still be at the cap)
        m.observe(0.002, 0.0)
    assert m.margin < 0.5 * RT_WORK_SHARE * 0.2


def test_realtime_radio_deliveries_of_one_instant_go_in_one_message_per_receiver():
    """Beacons arriving between ticks at the same instant reach a receiver in one message
    naming the tick they are heard at, in the order they were sent; another instant is
    another delivery (and timer); one arriving just as a tick starts goes inside that tick,
    by sender as in lockstep; a radio message never holds more than the byte limit of
    beacons unless one beacon alone is larger."""
    from antiflock_agents.beacon import Beacon
    from antiflock_agents.wire import RadioMsg, decode_radio, pack_beacon
    from sim_world.world_proc import RadioBatches

    zid = "fedcba9876543210"

    def beacon(sender: int, delta: bytes = b"") -> Beacon:
        return Beacon(sender, 7, 1.0, 2.0, 0.5, 3, False, (), delta, 0.0, 0)

    rb = RadioBatches(zid)
    b0, b1, b2, b3 = beacon(0), beacon(1), beacon(2), beacon(3)
    for j in (1, 2, 3):  # the radio routes one broadcast to each of its receivers in turn
        rb.add(j, b0, 0.25, 9, False)
    rb.add(0, b1, 0.25, 9, False)
    rb.add(3, b1, 0.25, 9, False)
    rb.add(3, b2, 0.35, 9, False)  # another instant (a bandwidth queue, a drawn latency)
    rb.add(3, b3, 0.2, 8, True)  # arrives as tick 8 starts
    rb.add(3, b0, 0.2, 8, True)
    out = rb.take()
    assert out == [(0.25, 9, {1: [b0], 2: [b0], 3: [b0, b1], 0: [b1]}), (0.35, 9, {3: [b2]})]
    assert rb.take() == []  # taken once
    assert rb.for_tick(7) == {} and rb.for_tick(8) == {3: [b0, b3]} and rb.for_tick(8) == {}
    msgs = rb.messages(9, out[0][2])
    assert [j for j, _ in msgs] == [0, 1, 2, 3]
    assert [decode_radio(p, j) for j, p in msgs] == [RadioMsg(0, 9, (b1,), zid), RadioMsg(1, 9, (b0,), zid),
                                                      RadioMsg(2, 9, (b0,), zid), RadioMsg(3, 9, (b0, b1), zid)]
    rb.add(1, b1, 0.5, 12, False)
    rb.add(1, b1, 0.4, 11, True)
    rb.clear()
    assert rb.take() == [] and rb.for_tick(11) == {}

    big = [beacon(s, bytes(400)) for s in range(5)]
    size = len(pack_beacon(big[0]))
    rb = RadioBatches(zid, limit=2 * size)
    msgs = rb.messages(4, {9: [*big, beacon(5, bytes(5000))]})  # the last is larger than the limit: alone
    parts = [decode_radio(p, 9).beacons for _, p in msgs]
    assert [len(p) for p in parts] == [2, 2, 1, 1]
    assert [b for p in parts for b in p] == [*big, beacon(5, bytes(5000))]
    assert msgs[0][1] == encode(RadioMsg(9, 4, tuple(big[:2]), zid))


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_an_answer_for_a_past_tick_is_counted_late_in_both_clocks(tmp_path, clock):
    """``late_commands`` counts answers for a past tick whichever the clock: lockstep drops
    them (the tick is exact); realtime flies them, the newest command holding, and a fresh
    answer for the tick then replaces it."""
    from antiflock_agents.beacon import Beacon
    from antiflock_agents.bus import Received
    from antiflock_agents.wire import CommandMsg
    from sim_world.world import WorldSim
    from sim_world.world_proc import WorldConfig, _World

    class Bus:
        zid = "fedcba9876543210"

    spec = MissionSpec(uavs=1, seed=1, duration_s=1.0, stop_coverage=None)
    w = _World(spec, WorldConfig("r1", tmp_path, clock=clock), Bus(), threading.Event())  # type: ignore[arg-type]
    w.sim = WorldSim(spec, None, "zenoh")
    zid = "00000000000000a0"
    w.roster.token(0, zid, True, 0)

    def command(tick: int, turn: float) -> Received:
        b = Beacon(0, tick, *w.sim.sent_pose(0), 1, True, (), b"\x01\x90")
        return Received(w.keys.command(0), encode(CommandMsg(0, tick, turn, 0.0, 0.0, 0, b, zid)))

    answers: dict = {}
    # an answer for a tick not yet sent is forged: rejected, neither late nor taken, and it
    # does not stand in the way of the real answers
    assert w._on_command(5, command(1000, 0.3), answers) is None and answers == {}
    assert w.rejected.as_dict() == {"command: for a tick not yet sent": 1}
    assert w.extra()["late_commands"] == 0
    took = w._on_command(5, command(4, 0.1), answers)  # answers tick 4 during tick 5
    assert w.extra()["late_commands"] == 1
    if clock == "lockstep":
        assert took is None and answers == {}
    else:
        assert took == 0 and answers[0].w == 0.1
        assert w._on_command(5, command(5, 0.2), answers) == 0 and answers[0].w == 0.2
        assert w.extra()["late_commands"] == 1


def test_a_full_radio_room_gives_way_to_beacons_heard_sooner(monkeypatch):
    """An agent holds realtime beacons until the tick they are heard at, in a bounded room.
    A sender that fills the room with beacons for the mission's last tick (in an open run
    anyone who knows the world's id can) must not keep the world's own beacons out: beacons
    heard sooner displace those held for the latest ticks, each counted; a message heard no
    sooner than everything held, with no room left, is refused and counted."""
    from antiflock_agents import runtime as rt
    from antiflock_agents.beacon import Beacon
    from antiflock_agents.bus import Received
    from antiflock_agents.wire import RadioMsg

    world = "fedcba9876543210"

    class Bus:
        zid = ZID

    monkeypatch.setattr(rt, "MAX_PENDING_RADIO", 6)  # the room, scaled down for the test
    spec = MissionSpec(uavs=3, seed=1, duration_s=10.0, stop_coverage=None)
    last = spec.max_ticks

    def radio(tick: int, *senders: int) -> Received:
        beacons = tuple(Beacon(j, max(tick - 1, 0), 10.0 * j, 5.0, 0.1, tick + 1, False, (), b"\x01") for j in senders)
        return Received("antiflock/r1/world/radio/0", encode(RadioMsg(0, tick, beacons, world)))

    async def go() -> rt._Agent:
        agent = rt._Agent(rt.AgentConfig(0, "r1", None), spec, Bus())  # type: ignore[arg-type]
        agent.world = world
        for _ in range(3):  # the room filled with beacons for the last tick
            agent._take_radio(radio(last, 1, 2))
        assert len(agent.pending_radio) == 6 and agent.rejected.total == 0
        agent._take_radio(radio(5, 1, 2))  # the world's, heard at tick 5: two of the last tick's give way
        agent._take_radio(radio(last, 1))  # heard no sooner than anything held, and no room: refused
        return agent

    agent = asyncio.run(go())
    assert [t for t, _ in agent.pending_radio] == [5, 5, last, last, last, last]  # the next ones first
    assert agent.rejected.as_dict() == {"radio: a held beacon displaced by one heard sooner": 2,
                                        "radio: more beacons than one tick can take": 1}
