"""The safe option of the anti-flocking policy: escape-circle filter (docs/safety.md).

Static guarantee (obstacles and the area's edge) under the turn-rate limit; neighbour
separation is a heuristic for now, exercised here on hand-built encounters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from antiflock_agents.geometry import Circle, Rect
from antiflock_agents.params import Params
from antiflock_agents.safety import SafetyFilter, circle_margin, escape_circles, escape_radius
from sim_world.engine import InprocEngine
from sim_world.kinematics import step_unicycle
from sim_world.mission import PAPER_OBSTACLES, MissionSpec

SAFE = Params(safe=True)


def run(initial, obstacles=(), seconds=120.0, params=SAFE, seed=1):
    spec = MissionSpec(params=params, uavs=len(initial), seed=seed, duration_s=seconds, stop_coverage=None,
                       obstacles=tuple(obstacles), initial=tuple(initial))
    return InprocEngine(spec).run()


def clearance_kept(r, obstacles, clearance):
    xy = r.trajectory[:, :, :2].reshape(-1, 2)
    for ob in obstacles:
        for x, y in xy:
            if ob.contains(x, y):
                return False
            sx, sy = ob.nearest_surface_point(x, y)
            if math.hypot(x - sx, y - sy) < clearance - 1e-6:
                return False
    return True


def test_full_rate_turn_stays_on_its_escape_circle():
    p = SAFE
    x, y, phi = np.array([500.0]), np.array([500.0]), np.array([0.3])
    (cx, cy), _ = escape_circles(p, 500.0, 500.0, 0.3)
    rho = escape_radius(p)
    for _ in range(200):
        x, y, phi = step_unicycle(x, y, phi, np.array([p.w_max]), p.v, p.T, p.w_max)
        assert math.hypot(x[0] - cx, y[0] - cy) == pytest.approx(rho, rel=1e-9)


def test_filter_leaves_the_nominal_command_alone_in_the_open():
    f = SafetyFilter(SAFE, [])
    assert f.filter(1000.0, 1000.0, 0.0, 0.07) == 0.07 and f.filtered == 0


def test_aimed_at_an_obstacle_corner_at_full_speed():
    square = Rect.centred(1000.0, 1000.0, 200.0, 200.0)
    # 250 m from the lower-left corner, flying straight at it
    start = (900.0 - 177.0, 900.0 - 177.0, math.radians(45.0))
    r = run([start], [square], seconds=200.0)
    assert r.summary["obstacle_intrusions"] == 0
    assert clearance_kept(r, [square], SAFE.clearance)


def test_at_the_area_edge_heading_out():
    # 200 m from the left edge, heading straight out
    r = run([(200.0, 1000.0, math.pi)], seconds=200.0)
    assert r.summary["out_of_area_s"] == 0.0
    assert (r.trajectory[:, 0, 0] >= 0).all()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_property_random_states_keep_the_static_guarantee(seed):
    rng = np.random.default_rng(seed)
    obstacles = PAPER_OBSTACLES
    rho = escape_radius(SAFE)
    while True:  # a random state for which the invariant holds
        x, y, phi = rng.uniform(0, 2000), rng.uniform(0, 2000), rng.uniform(-math.pi, math.pi)
        if max(circle_margin(SAFE, obstacles, cx, cy, rho) for cx, cy in escape_circles(SAFE, x, y, phi)) >= 0:
            break
    r = run([(x, y, phi)], obstacles, seconds=60.0, seed=seed)
    assert r.summary["obstacle_intrusions"] == 0 and r.summary["out_of_area_s"] == 0.0
    assert clearance_kept(r, obstacles, SAFE.clearance)


def test_safe_swarm_with_the_paper_obstacles_never_enters_one():
    for seed in (1, 2, 3):
        r = InprocEngine(MissionSpec(params=SAFE, seed=seed, obstacles=PAPER_OBSTACLES, duration_s=320.0,
                                     stop_coverage=None)).run()
        assert r.summary["obstacle_intrusions"] == 0 and r.summary["out_of_area_s"] == 0.0
        assert r.summary["coverage_final"] > 0.85


@pytest.mark.parametrize("name, starts", [
    ("head-on", [(700.0, 1000.0, 0.0), (1300.0, 1000.0, math.pi)]),
    ("crossing", [(700.0, 1000.0, 0.0), (1000.0, 700.0, math.pi / 2)]),
    ("overtaking", [(800.0, 1000.0, 0.0), (900.0, 1000.0, 0.0)]),
])
def test_two_uav_encounters_keep_separation(name, starts):
    r = run(starts, seconds=120.0)
    assert r.summary["separation_violations"] == 0, name
    assert r.summary["min_separation_m"] >= SAFE.separation


def test_targets_inside_obstacles_are_never_chosen(tmp_path):
    import csv
    circle = Circle(1000.0, 1000.0, 150.0)
    spec = MissionSpec(params=SAFE, uavs=3, seed=2, duration_s=200.0, stop_coverage=None, obstacles=(circle,))
    InprocEngine(spec, out=tmp_path / "r").run()
    rows = list(csv.DictReader((tmp_path / "r" / "trajectory.csv").read_text().splitlines()))
    targets = {(float(r["target_x"]), float(r["target_y"])) for r in rows}
    assert len(targets) > 10
    assert not any(math.hypot(x - 1000.0, y - 1000.0) < 150.0 + SAFE.clearance for x, y in targets)
