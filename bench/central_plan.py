"""A yardstick for coverage policies: the time a central planner that knows every starting
pose needs to sweep the area in lanes, beside the lower bound LB = L·W / (N · 2 Rs · v).

Issue 15 asks a policy for a mean t99 ≤ 1.8 × LB. LB assumes a swath of new ground from the
first tick; ``coverage_bound.py`` adds where the UAVs start. Neither knows that a UAV turns
on a 90 m radius and that a swath is 300 m wide, which is what costs `sweep` its time
(docs/policies/tuning.md). This script asks the converse: how fast can the swarm be if one
planner, knowing every pose, hands out the lanes?

The model (pessimistic where it is not exact):

- the lanes of `sweep`: ``ceil(short side / 2 Rs)`` along the longer side; a UAV flying a
  lane's centre line senses the lane's whole width; as in `sweep`, it flies a lane only a
  turn radius inside the area's ends (the U-turn after it stays inside), and the corner
  cells no such run senses stay open;
- what is open: every cell not sensed at the first tick (the sensors' discs at the seeded
  starting poses, ``sim_world.initial``); in each lane, each run of columns with an open
  cell (runs with at least ``--gap`` columns without one between them are separate) is cut
  into pieces at most ``L / --segments`` long: a *task*, flown from its first open column to
  its last in either direction; the smallest tasks may be left, so long as they and the
  corner cells are at most 1 % of the cells (t99);
- a UAV flies from its pose, and from the end of one task to the start of the next, by the
  shortest path of bounded turning radius v / w_max (Dubins, ``bench/dubins.py``; it may
  leave the area, which ``--fly`` reports); nothing sensed on the way counts;
- the plan: each task (in one direction) given to one UAV, in an order; its time is the
  longest UAV's flight / v. OR-tools' vehicle-routing solver minimises that (a global span
  cost), from a cheapest-insertion start improved by guided local search for ``--seconds``
  per seed: a good plan, not a proven optimum, so the figure is an upper bound of what such
  a planner can reach, and a policy that senses on the way and stops at 99 % may do better
  than it at times. The search stops on a time limit: figures vary by a few hundredths
  between runs and machines.

With ``--fly`` each plan is also flown in the single-process engine (paper radio, lockstep):
every UAV is handed its own list of lanes at the start (``PlannedRoute``, a policy of this
script, not of the project) and flies it on its own map — to a lane's start along the
shortest path of bounded turn, then along its centre line; a lane its map shows swept is
skipped. That is what a swarm whose every UAV knew every starting pose would do with the
plan, the sensing on the way and the 99 % stop included (t99 of the run, × LB).

    pip install 'antiflock[plan]'
    python bench/central_plan.py [--uavs 5,10,20] [--seeds 10] [--seconds 40] [--segments 6] [--fly]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np
import numpy.typing as npt

from antiflock_agents.api import Context, Decision, Observation, Policy
from antiflock_agents.geometry import Grid
from antiflock_agents.mission import MissionSpec
from antiflock_agents.params import Params
from bench import dubins
from bench._common import machine, table
from deploy.policy_study import lower_bound
from sim_world.engine import InprocEngine
from sim_world.initial import initial_poses

F = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Instance:
    """Start → task (``start``, n × J) and task → task (``hop``, J × J) flight, m; each
    task's own flight (``sweep``, J); tasks 2k and 2k + 1 are task k's two directions, each
    (``lanes``, J × 4) flown along its lane from one along-coordinate to another: (from,
    across, heading, to) in the frame of the lanes (x, y, φ when ``horizontal``, else y, x,
    π/2 − φ)."""

    start: F
    hop: F
    sweep: F
    lanes: F
    horizontal: bool
    cells: F  # open cells of each task (J: the same for both directions)
    unreachable: int  # open cells no lane's run senses (they count against the 1 %)
    left_open: int  # those and the open cells of the tasks left out: at most 1 % of the grid
    lb_m: float  # LB as a flight, m

    @property
    def tasks(self) -> int:
        return len(self.sweep) // 2


def instance(p: Params, n: int, seed: int, segments: int = 6, gap: int = 2) -> Instance:
    g = Grid.from_params(p)
    poses = initial_poses(p, n, seed)
    cx, cy = g.cx.reshape(g.ny, g.nx), g.cy.reshape(g.ny, g.nx)
    sensed = np.zeros((g.ny, g.nx), dtype=bool)
    for x, y, _ in poses:
        sensed |= (cx - x) ** 2 + (cy - y) ** 2 < p.Rs ** 2
    horizontal = p.area_w >= p.area_h
    if not horizontal:  # work in (along, across): the lanes along the longer side
        sensed, cx, cy = sensed.T, cy.T, cx.T
        poses = np.stack([poses[:, 1], poses[:, 0], math.pi / 2 - poses[:, 2]], axis=1)
    long_side, short = max(p.area_w, p.area_h), min(p.area_w, p.area_h)
    m = max(1, math.ceil(short / (2.0 * p.Rs) - 1e-9))
    width = short / m
    lane_of = np.minimum((cy[:, 0] / width).astype(np.int64), m - 1)
    along = cx[0]
    r = p.v / p.w_max
    # as in `sweep`, a lane is flown a turn radius inside the area's ends, so that the U-turn
    # that follows stays inside; the cells that no point of that run senses stay open
    run_lo, run_hi = min(r, long_side / 2), max(long_side - r, long_side / 2)
    centre = (lane_of[:, None] + 0.5) * width
    sensable = np.hypot(np.maximum(np.maximum(run_lo - cx, cx - run_hi), 0.0), cy - centre) < p.Rs
    unreachable = int((~sensed & ~sensable).sum())
    piece = long_side / segments
    rows: list[tuple[float, float, float, float, int]] = []  # start, across, heading, end, open cells
    for lane in range(m):
        open_ = (~sensed & sensable)[lane_of == lane]
        cols = np.flatnonzero(open_.any(axis=0))
        if not cols.size:
            continue
        c = float((lane + 0.5) * width)
        for run in np.split(cols, np.flatnonzero(np.diff(cols) > gap) + 1):
            lo, hi = float(along[run[0]]), float(along[run[-1]])
            k = max(1, math.ceil((hi - lo) / piece - 1e-9))
            cuts = np.linspace(lo, hi, k + 1)
            for q in range(k):
                a0, a1 = float(cuts[q]), float(cuts[q + 1])
                inside = (along >= a0) & ((along <= a1) if q == k - 1 else (along < a1))
                n_open = int(open_[:, inside].sum())
                f0, f1 = (min(max(a, run_lo), run_hi) for a in (a0, a1))  # flown within the run
                rows += [(f0, c, 0.0, f1, n_open), (f1, c, math.pi, f0, n_open)]
    t = np.array(rows).reshape(-1, 5)
    cells = t[::2, 4]
    order = np.argsort(cells, kind="stable")
    # t99: the smallest pieces may stay open, with the cells no run senses, up to 1 % in all
    left = order[np.cumsum(cells[order]) <= 0.01 * g.size - unreachable]
    keep = np.setdiff1d(np.arange(len(cells)), left)
    left_open = unreachable + int(cells[left].sum())
    t = t[np.sort(np.concatenate([2 * keep, 2 * keep + 1]))]
    hop = dubins.length(t[:, 3][:, None], t[:, 1][:, None], t[:, 2][:, None], t[:, 0][None], t[:, 1][None],
                        t[:, 2][None], r)
    start = dubins.length(poses[:, 0][:, None], poses[:, 1][:, None], poses[:, 2][:, None], t[:, 0][None],
                          t[:, 1][None], t[:, 2][None], r)
    if not (np.isfinite(start).all() and np.isfinite(hop).all()):
        raise ValueError("a transit of the instance is not finite")
    return Instance(start, hop, np.abs(t[:, 3] - t[:, 0]), t[:, :4].copy(), horizontal, t[:, 4].copy(), unreachable,
                    left_open, lower_bound(p, n) * p.v)


def solve(inst: Instance, seconds: int) -> tuple[list[float], list[list[int]]]:
    """Each UAV's flight (m) and its tasks in order, in the best plan found."""
    try:
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2
    except ImportError:
        sys.exit("bench/central_plan.py needs OR-tools: pip install 'antiflock[plan]'")
    n, j = inst.start.shape
    end = n + j  # every UAV ends at a node that costs nothing to reach
    big = 10 ** 9
    cost = np.full((end + 1, end + 1), big, dtype=np.int64)
    cost[:n, n:end] = np.round(inst.start + inst.sweep[None]).astype(np.int64)
    cost[n:end, n:end] = np.round(inst.hop + inst.sweep[None]).astype(np.int64)
    cost[:end, end] = 0
    mgr = pywrapcp.RoutingIndexManager(end + 1, n, list(range(n)), [end] * n)
    model = pywrapcp.RoutingModel(mgr)
    arc = model.RegisterTransitCallback(lambda a, b: int(cost[mgr.IndexToNode(a), mgr.IndexToNode(b)]))
    model.SetArcCostEvaluatorOfAllVehicles(arc)
    model.AddDimension(arc, 0, big, True, "flight")
    model.GetDimensionOrDie("flight").SetGlobalSpanCostCoefficient(100)
    for k in range(inst.tasks):  # exactly one direction of each task
        model.AddDisjunction([mgr.NodeToIndex(n + 2 * k), mgr.NodeToIndex(n + 2 * k + 1)], 10 ** 8, 1)
    prm = pywrapcp.DefaultRoutingSearchParameters()
    prm.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PARALLEL_CHEAPEST_INSERTION
    prm.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    prm.time_limit.seconds = seconds
    sol = model.SolveWithParameters(prm)
    if sol is None:
        sys.exit("OR-tools found no plan")
    flights: list[float] = []
    routes: list[list[int]] = []
    for v in range(n):
        i, total, route = model.Start(v), 0, []
        while not model.IsEnd(i):
            nxt = sol.Value(model.NextVar(i))
            total += int(cost[mgr.IndexToNode(i), mgr.IndexToNode(nxt)])
            if n <= mgr.IndexToNode(nxt) < end:
                route.append(mgr.IndexToNode(nxt) - n)
            i = nxt
        flights.append(float(total))
        routes.append(route)
    flown = sum(len(r) for r in routes)
    if flown < inst.tasks:  # a task left out (its penalty paid): not a plan of the model
        sys.exit(f"OR-tools left {inst.tasks - flown} of {inst.tasks} tasks out")
    return flights, routes


class PlannedRoute(Policy):
    """Flies the lanes ``routes[uav]`` hands it, in order (lanes along x): to each lane's
    start by ``dubins.first_turn``, then along the centre line to its end; a lane with no
    open cell left ahead on the UAV's own map is skipped; at the end it circles. ``routes``
    is a class attribute that ``fly`` sets, so it flies only in the single-process engine."""

    name: ClassVar[str] = "planned-route"
    options: ClassVar[dict[str, Any]] = {}
    routes: ClassVar[dict[int, list[tuple[float, float, float, float]]]] = {}

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        p, g = ctx.params, ctx.grid
        self.route = list(self.routes.get(ctx.uav, []))
        self.sweeping = False
        self.r = p.v / p.w_max
        self.m = max(1, math.ceil(p.area_h / (2.0 * p.Rs) - 1e-9))
        self.width = p.area_h / self.m
        self.row_lane = np.minimum(np.floor(np.asarray(g.cy).reshape(g.ny, g.nx)[:, 0] / self.width), self.m - 1)
        self.col_x = np.asarray(g.cx).reshape(g.ny, g.nx)[0]

    def _open_ahead(self, obs: Observation, lane: tuple[float, float, float, float]) -> bool:
        a0, c, h, a1 = lane
        d = 1.0 if h == 0.0 else -1.0
        lo, hi = min(a0, a1), max(a0, a1)
        if self.sweeping:  # only what is still ahead
            lo, hi = (max(lo, obs.x - 20.0), hi) if d > 0 else (lo, min(hi, obs.x + 20.0))
        half = self.ctx.grid.cell / 2 + 0.1
        cols = (self.col_x >= lo - half) & (self.col_x <= hi + half)
        rows = self.row_lane == min(math.floor(c / self.width), self.m - 1)
        g = self.ctx.grid
        seen = obs.coverage.reshape(g.ny, g.nx)[np.ix_(rows, cols)]
        return bool((seen == 0).any())

    def decide(self, obs: Observation) -> Decision:
        p = self.ctx.params
        while self.route:
            a0, c, h, a1 = self.route[0]
            d = 1.0 if h == 0.0 else -1.0
            if (self.sweeping and (obs.x - a1) * d > 0) or not self._open_ahead(obs, self.route[0]):
                self.route.pop(0)
                self.sweeping = False
                continue
            if not self.sweeping:
                u, rest = dubins.first_turn(obs.x, obs.y, obs.phi, a0, c, h, self.r, p.v * p.T)
                on_lane = abs(obs.y - c) < 25.0 and abs(math.remainder(obs.phi - h, math.tau)) < 0.35 \
                    and -40.0 < (obs.x - a0) * d < 40.0
                if rest >= 30.0 and not on_lane:
                    return Decision(w=u * p.w_max, target=(a0, c))
                self.sweeping = True
            return Decision(target=(obs.x + d * 80.0, c))
        return Decision(w=p.w_max)


def fly(p: Params, n: int, seed: int, inst: Instance, routes: list[list[int]]) -> dict[str, float]:
    """The plan flown: t99 / LB (nan if 99 % was not reached in 20 minutes), the time spent
    out of the area (s, all UAVs) and the separation violations (``PlannedRoute`` has no
    collision term)."""
    if not inst.horizontal:
        sys.exit("--fly needs lanes along x (area_w >= area_h)")
    from bench import central_plan  # the engine loads the class from there, also when this runs as __main__

    lanes = [(float(a), float(c), float(h), float(b)) for a, c, h, b in inst.lanes]
    central_plan.PlannedRoute.routes = {u: [lanes[j] for j in r] for u, r in enumerate(routes)}
    spec = MissionSpec(duration_s=1200.0, name="central-plan", uavs=n, seed=seed, params=p,
                       policies=("bench.central_plan:PlannedRoute",))
    s = InprocEngine(spec).run().summary
    t99 = s.get("t99_s")
    return {"t99": float(t99) / lower_bound(p, n) if t99 else float("nan"),
            "out_of_area_s": float(s["out_of_area_s"]), "violations": float(s["separation_violations"])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uavs", default="5,10,20")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seconds", type=int, default=40, help="solver time per seed")
    ap.add_argument("--segments", type=int, default=6, help="a task is at most L / this long")
    ap.add_argument("--gap", type=int, default=2, help="runs of open columns further apart are separate tasks")
    ap.add_argument("--fly", action="store_true", help="also fly each plan in the single-process engine")
    a = ap.parse_args(argv)
    p = Params()
    print(machine())
    rows = []
    for n in (int(s) for s in a.uavs.split(",")):
        out: list[float] = []
        flown: list[dict[str, float]] = []
        for seed in range(1, a.seeds + 1):
            inst = instance(p, n, seed, a.segments, a.gap)
            flights, routes = solve(inst, a.seconds)
            out.append(max(flights) / inst.lb_m)
            line = (f"N = {n}, seed {seed}: {inst.tasks} tasks, plan {out[-1]:.2f} × LB "
                    f"(mean UAV flight {np.mean(flights) / inst.lb_m:.2f} × LB)")
            if a.fly:
                flown.append(fly(p, n, seed, inst, routes))
                f = flown[-1]
                line += (f", flown: t99 {f['t99']:.2f} × LB, {f['out_of_area_s']:.1f} s out of the area, "
                         f"{f['violations']:.0f} separation violations")
            print(line, flush=True)
        row: list[object] = [n, a.seeds, f"{np.mean(out):.2f}", f"{min(out):.2f}–{max(out):.2f}"]
        if a.fly:
            t = np.array([f["t99"] for f in flown])
            ok = t[np.isfinite(t)]
            row += [f"{ok.mean():.2f}" if ok.size else "—", f"{ok.min():.2f}–{ok.max():.2f}" if ok.size else "—",
                    int((~np.isfinite(t)).sum()), f"{np.mean([f['out_of_area_s'] for f in flown]):.1f}",
                    int(sum(f["violations"] for f in flown))]
        rows.append(row)
    head = ["N", "seeds", "central plan, mean × LB", "range"]
    if a.fly:
        head += ["flown: t99, mean × LB", "range", "not at 99 %", "out of the area, s per run",
                 "separation violations"]
    print(table(head, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
