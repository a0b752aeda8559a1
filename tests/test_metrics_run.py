"""The per-run metrics of docs/outputs.md on hand-built situations: map staleness against
ground truth, duplicated coverage; the single-process engine's values."""

from __future__ import annotations

import numpy as np
import pytest

from antiflock_agents.errors import ConfigError
from antiflock_agents.geometry import Grid, Rect
from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from sim_world.engine import InprocEngine
from sim_world.metrics import STALENESS_BINS, GroundTruth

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
