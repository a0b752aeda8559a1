"""bench/central_plan.py's model (the solver, OR-tools, is an optional extra and not needed
here): the lane pieces a plan hands out, and the policy that flies them."""

from __future__ import annotations

import math

import numpy as np

from antiflock_agents.geometry import Grid
from antiflock_agents.mission import MissionSpec
from antiflock_agents.params import Params
from bench import central_plan as cp
from sim_world.engine import InprocEngine
from sim_world.initial import initial_poses


def test_the_pieces_cover_what_is_open_but_at_most_one_percent_and_stay_a_turn_inside():
    p = Params()
    g = Grid.from_params(p)
    r = p.v / p.w_max
    for n, seed in ((5, 1), (20, 3)):
        inst = cp.instance(p, n, seed)
        poses = initial_poses(p, n, seed)
        d2 = (g.cx[None, :] - poses[:, :1]) ** 2 + (g.cy[None, :] - poses[:, 1:2]) ** 2
        open_at_start = int((d2 >= p.Rs ** 2).all(axis=0).sum())
        assert int(inst.cells[::2].sum()) + inst.left_open == open_at_start
        assert 0 < inst.unreachable <= inst.left_open <= 0.01 * g.size
        fwd, back = inst.lanes[::2], inst.lanes[1::2]
        assert np.array_equal(fwd[:, [3, 1, 0]], back[:, [0, 1, 3]])  # one piece, both ways
        assert (fwd[:, 2] == 0.0).all() and (back[:, 2] == math.pi).all()
        assert (inst.lanes[:, [0, 3]] >= r - 1e-9).all() and (inst.lanes[:, [0, 3]] <= p.area_w - r + 1e-9).all()
        assert np.array_equal(inst.sweep, np.abs(inst.lanes[:, 3] - inst.lanes[:, 0]))
        assert inst.start.shape == (n, len(inst.lanes)) and np.isfinite(inst.start).all()
        # the next piece of a lane, straight on: the transit is the gap between them
        for j in range(0, len(inst.lanes) - 2, 2):
            if fwd[j // 2 + 1, 1] == fwd[j // 2, 1] and fwd[j // 2 + 1, 0] >= fwd[j // 2, 3]:
                assert abs(inst.hop[j, j + 2] - (fwd[j // 2 + 1, 0] - fwd[j // 2, 3])) < 1e-6


def test_planned_route_flies_onto_its_lane_and_along_it():
    p = Params()
    c = 3.5 * p.area_h / 7  # the middle lane's centre line
    cp.PlannedRoute.routes = {0: [(500.0, c, 0.0, 1500.0)]}
    try:
        spec = MissionSpec(duration_s=180.0, uavs=1, seed=2, stop_coverage=None,
                           policies=("bench.central_plan:PlannedRoute",))
        run = InprocEngine(spec).run()
    finally:
        cp.PlannedRoute.routes = {}
    tr = run.trajectory[:, 0, :]
    end = (np.abs(tr[:, 1] - c) < 10.0) & (tr[:, 0] >= 1495.0)
    assert end.any()  # it got to the lane's end
    tr = tr[:int(np.argmax(end))]  # and then circles: up to there
    on = np.flatnonzero((np.abs(tr[:, 1] - c) < 10.0) & (tr[:, 0] > 520.0) & (tr[:, 0] < 1480.0))
    assert on.size > 200  # it flew the lane's centre line, eastwards
    assert np.all(np.diff(tr[on, 0]) > 0)
