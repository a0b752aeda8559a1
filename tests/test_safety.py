"""The safe option of the anti-flocking policy: committed escape circles (docs/safety.md).

The static guarantee (obstacles, the area's edge) and the pair rule (separation) under the
turn-rate limit: hand-built encounters through the engine, adversarial commands through a
small harness that feeds the filters stale beacons, and the first-contact bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from antiflock_agents.api import Neighbour as NeighbourView
from antiflock_agents.geometry import Rect
from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec, RadioConfig
from antiflock_agents.params import Params
from antiflock_agents.safety import (
    SafetyFilter,
    circle_centre,
    circle_margin,
    committed_circles,
    drift_bound,
    escape_circles,
    escape_radius,
    first_contact_gap,
    initial_side,
    next_state,
    pair_gap,
)
from sim_world.engine import InprocEngine
from sim_world.kinematics import step_unicycle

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


@pytest.mark.long
def test_safe_swarm_with_the_paper_obstacles_never_enters_one():
    for seed in (1, 2, 3):
        r = InprocEngine(MissionSpec(params=SAFE, seed=seed, obstacles=PAPER_OBSTACLES, duration_s=320.0,
                                     stop_coverage=None)).run()
        assert r.summary["obstacle_intrusions"] == 0 and r.summary["out_of_area_s"] == 0.0
        assert r.summary["coverage_final"] > 0.85


def min_pair_distance(r):
    """The smallest distance between two UAVs at any tick of a run, from the trajectory."""
    xy = r.trajectory[:, :, :2]
    d = np.hypot(xy[:, :, None, 0] - xy[:, None, :, 0], xy[:, :, None, 1] - xy[:, None, :, 1])
    n = xy.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


@pytest.mark.parametrize("name, starts", [
    ("head-on", [(600.0, 1000.0, 0.0), (1400.0, 1000.0, math.pi)]),
    ("head-on, offset to the wrong side", [(600.0, 1000.0, 0.0), (1400.0, 1040.0, math.pi)]),
    ("crossing", [(600.0, 1000.0, 0.0), (1000.0, 600.0, math.pi / 2)]),
    ("overtaking", [(700.0, 1000.0, 0.0), (1000.0, 1000.0, 0.0)]),
    ("four converging", [(600.0, 1000.0, 0.0), (1400.0, 1000.0, math.pi), (1000.0, 600.0, math.pi / 2),
                         (1000.0, 1400.0, -math.pi / 2)]),
])
def test_hand_built_encounters_keep_separation(name, starts):
    for policy_seed in (1, 2):
        r = run(starts, seconds=120.0, seed=policy_seed)
        assert r.summary["separation_violations"] == 0, name
        assert min_pair_distance(r) >= SAFE.separation, name


# --- the pair rule against adversarial commands ------------------------------------------


def fly(starts, nominal, *, latency=1, ticks=300, params=SAFE):
    """Fly UAVs with safety filters only: ``nominal(i, k, x, y, phi) -> w`` is the command the
    filter must make safe. Beacons reach every other UAV ``latency`` ticks late. Returns the
    poses (ticks+1, n, 3), the committed sides (ticks+1, n) and the filters."""
    n = len(starts)
    filters = [SafetyFilter(params, ()) for _ in range(n)]
    pose = np.array(starts, dtype=float)
    sides0 = [initial_side(params, (), *pose[i]) for i in range(n)]
    # before tick 0 everyone loitered: a beacon of the start pose with w = side·w_max has the
    # same committed circle as every earlier one
    history = [[(pose[i].copy(), sides0[i] * params.w_max, sides0[i]) for i in range(n)]]
    poses, sides = [pose.copy()], [sides0]
    for k in range(ticks):
        sent = k - latency
        cmds, ks = [], []
        for i in range(n):
            views = []
            for j in range(n):
                if j == i:
                    continue
                pj, wj, sj = history[max(sent, -1) + 1][j]  # history[0]: the loitering before tick 0
                views.append(NeighbourView(j, *pj, age_ticks=latency, w=wj, side=sj))
            w = filters[i].filter(*pose[i], nominal(i, k, *pose[i]), views, k)
            cmds.append(w)
            ks.append(filters[i].side)
        history.append([(pose[i].copy(), cmds[i], ks[i]) for i in range(n)])
        pose = np.array([next_state(params, *pose[i], cmds[i]) for i in range(n)])
        poses.append(pose.copy())
        sides.append(ks)
    return np.array(poses), np.array(sides), filters


def assert_separated(poses, sides, params=SAFE):
    n = poses.shape[1]
    for k in range(1, poses.shape[0]):
        for i in range(n):
            for j in range(i + 1, n):
                d = math.hypot(*(poses[k, i, :2] - poses[k, j, :2]))
                assert d >= params.separation, f"tick {k}: UAVs {i},{j} {d:.1f} m apart"
                ci = circle_centre(params, *poses[k, i], int(sides[k, i]))
                cj = circle_centre(params, *poses[k, j], int(sides[k, j]))
                assert pair_gap(params, ci, cj) >= params.separation - 1e-6, f"tick {k}: discs of {i},{j}"


def random_starts(rng, n, params=SAFE, spread=450.0, latency=1):
    """Poses around the centre whose committed discs are ``separation`` apart."""
    rho = escape_radius(params)
    out: list[tuple[float, float, float]] = []
    while len(out) < n:
        x, y = 1000.0 + rng.uniform(-spread, spread), 1000.0 + rng.uniform(-spread, spread)
        phi = rng.uniform(-math.pi, math.pi)
        c = circle_centre(params, x, y, phi, initial_side(params, (), x, y, phi))
        if all(pair_gap(params, c, circle_centre(params, *o, initial_side(params, (), *o))) >= params.separation
               for o in out) and circle_margin(params, (), *c, rho) >= 0:
            out.append((x, y, phi))
    return out


def converge(target=(1000.0, 1000.0), params=SAFE):
    """The worst nominal law for separation: everybody steers at one point at full rate."""
    def w(i, k, x, y, phi):
        want = math.atan2(target[1] - y, target[0] - x)
        e = (want - phi + math.pi) % (2 * math.pi) - math.pi
        return math.copysign(params.w_max, e) if abs(e) > 0.05 else 0.0
    return w


def test_the_adversary_collides_without_the_filter():
    """Not vacuous: the converging commands, unfiltered, bring pairs well within 30 m."""
    rng = np.random.default_rng(5)
    pose = np.array(random_starts(rng, 4))
    law, worst = converge(), math.inf
    for k in range(300):
        pose = np.array([next_state(SAFE, *pose[i], law(i, k, *pose[i])) for i in range(4)])
        d = np.hypot(pose[:, None, 0] - pose[None, :, 0], pose[:, None, 1] - pose[None, :, 1])
        worst = min(worst, float(d[np.triu_indices(4, 1)].min()))
    assert worst < SAFE.separation / 3


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 5), st.sampled_from(["converge", "random"]))
def test_property_pair_rule_holds_against_any_command(seed, n, adversary):
    rng = np.random.default_rng(seed)
    starts = random_starts(rng, n)
    if adversary == "converge":
        nominal = converge()
    else:
        cmd = rng.uniform(-SAFE.w_max, SAFE.w_max, size=(400, n))
        nominal = lambda i, k, *_: float(cmd[k // 8 * 8 % 400, i])  # noqa: E731 - held for 8 ticks
    poses, sides, filters = fly(starts, nominal, ticks=300)
    assert_separated(poses, sides)
    assert sum(f.lost for f in filters) == 0


@pytest.mark.parametrize("latency", [2, 4])
def test_stale_poses_under_latency_keep_the_pair_rule(latency):
    """Beacons L ticks old: each neighbour's circle is inflated by δ·L, and it still holds."""
    rng = np.random.default_rng(7)
    poses, sides, _ = fly(random_starts(rng, 4), converge(), latency=latency, ticks=300)
    assert_separated(poses, sides)


def test_an_older_pose_blocks_what_a_fresh_one_allows():
    f = SafetyFilter(SAFE, ())
    # a neighbour ahead whose circle is a little more than separation + δ from ours
    x, y, phi = 1000.0, 1000.0, 0.0
    side = initial_side(SAFE, (), x, y, phi)
    c = circle_centre(SAFE, x, y, phi, side)
    delta = drift_bound(SAFE)
    gap = SAFE.separation + 3 * delta
    qx = c[0] + 2 * escape_radius(SAFE) + gap
    # place the neighbour so that its (loitering) committed circle is centred at (qx, c[1])
    nphi = math.pi
    nside = 1
    ox, oy = circle_centre(SAFE, 0.0, 0.0, nphi, nside)
    nx, ny = qx - ox, c[1] - oy

    def decide(age):
        g = SafetyFilter(SAFE, (), side=side)
        return g.filter(x, y, phi, 0.0, [NeighbourView(1, nx, ny, nphi, age, nside * SAFE.w_max, nside)], 10)

    assert f.delta == pytest.approx(delta)
    assert decide(1) == 0.0  # straight on is fine with a fresh pose
    assert decide(8) != 0.0  # the same pose 8 ticks old could have closed in: not allowed


def test_loitering_is_always_admissible():
    rng = np.random.default_rng(3)
    for _ in range(200):
        f = SafetyFilter(SAFE, (), side=int(rng.choice([-1, 1])))
        x, y, phi = rng.uniform(400, 1600), rng.uniform(400, 1600), rng.uniform(-math.pi, math.pi)
        c0 = circle_centre(SAFE, x, y, phi, f.side)
        x1, y1, _ = next_state(SAFE, x, y, phi, 0.0)
        cx, cy = f._centres(x1, y1, phi, np.array([f.side * SAFE.w_max]), f.side)
        assert math.hypot(cx[0] - c0[0], cy[0] - c0[1]) < 1e-9
        balls = np.column_stack([rng.uniform(0, 2000, 6), rng.uniform(0, 2000, 6), rng.uniform(0, 60, 6)])
        assert f._pair_ok(cx, cy, c0, balls).all()


def test_side_change_only_when_clear_of_both_circles_of_every_neighbour():
    # blocked ahead on the left circle, the right one clear: the filter changes sides
    x, y, phi = 1000.0, 1000.0, 0.0
    f = SafetyFilter(SAFE, (), side=1)
    (lx, ly), _ = escape_circles(SAFE, x, y, phi)
    rho = escape_radius(SAFE)
    # a loitering neighbour whose left circle sits just ahead-left of ours
    nphi = math.pi
    ox, oy = circle_centre(SAFE, 0.0, 0.0, nphi, 1)
    target = (lx + 2 * rho + SAFE.separation + 1.0, ly + 60.0)
    nb = NeighbourView(1, target[0] - ox, target[1] - oy, nphi, 1, SAFE.w_max, 1)
    w = f.filter(x, y, phi, -SAFE.w_max, [nb], 5)  # the command: a hard right turn
    assert f.side == -1 and f.swaps == 1 and w == -SAFE.w_max
    # with the neighbour's other circle in the way of our right circle, no side change
    f2 = SafetyFilter(SAFE, (), side=1)
    _, (rx, ry) = escape_circles(SAFE, x, y, phi)
    # a second neighbour, loitering on its left circle (far from ours) while its right
    # circle — which it could change to at this very tick — is 5 m from our right circle
    ox2, oy2 = circle_centre(SAFE, 0.0, 0.0, math.pi, -1)
    nb2 = NeighbourView(2, rx + 2 * rho + 5.0 - ox2, ry - oy2, math.pi, 1, SAFE.w_max, 1)
    assert pair_gap(SAFE, (lx, ly), committed_circles(SAFE, nb2)[0]) > 100.0
    f2.filter(x, y, phi, -SAFE.w_max, [nb, nb2], 5)
    assert f2.side == 1 and f2.swaps == 0


def test_first_contact_bound_holds_for_the_paper_values():
    """Pairs coming into radio range cannot have discs closer than the separation before they
    have heard each other, for latencies of 1 and 2 ticks (docs/safety.md)."""
    for latency in (1, 2):
        assert first_contact_gap(SAFE, latency, headings=36) >= SAFE.separation
    # and the search is not vacuous: a shorter radio range breaks it
    assert first_contact_gap(SAFE.replace(Rc=380.0), 1, headings=36) < SAFE.separation


@pytest.mark.long
def test_swarm_under_latency_keeps_separation():
    """20 UAVs with the anti-flocking law and beacons 3 ticks late: no pair closer than 30 m."""
    spec = MissionSpec(params=SAFE, uavs=20, seed=3, duration_s=120.0, stop_coverage=None,
                       radio=RadioConfig(latency_ticks=3))
    r = InprocEngine(spec).run()
    assert r.summary["separation_violations"] == 0
    assert r.summary["min_separation_m"] >= SAFE.separation
    assert r.summary["out_of_area_s"] == 0.0


def test_the_filter_keeps_a_silent_neighbour_for_safe_hold():
    """A neighbour that falls silent leaves N_i after neighbour_hold but stays in the safety
    filter, with a growing margin, until safe_hold."""
    from antiflock_agents.core import AgentCore, Pose
    from antiflock_agents.geometry import Grid

    grid = Grid.from_params(SAFE)
    core, other = AgentCore(0, SAFE, grid, ()), AgentCore(1, SAFE, grid, ())
    _, beacon = other.step(0, Pose(1200.0, 1000.0, 0.0))
    assert beacon.side in (-1, 1)
    core.receive(1, beacon)  # sent at tick 0, heard at tick 1 (a radio delay is at least a tick)
    hold, safe_hold = round(SAFE.neighbour_hold / SAFE.T), round(SAFE.safe_hold / SAFE.T)
    assert [n.uav for n in core.neighbours(hold)] == [1] and core.silent_neighbours(hold) == ()
    assert core.neighbours(hold + 1) == () and [n.uav for n in core.silent_neighbours(hold + 1)] == [1]
    assert core.silent_neighbours(safe_hold)[0].age_ticks == safe_hold  # age counts from the send
    assert core.silent_neighbours(safe_hold + 1) == ()
