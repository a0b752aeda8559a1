"""``sweep``: lanes swept in turn, handed out by a swarm-wide greedy auction that every UAV
runs on what it knows — a coverage policy written on the public API only
(:mod:`antiflock_agents.api`), built to beat the paper's method (docs/policies/report.md
says by how much: not yet by the margin it was built for).

The area is cut into ``m`` parallel lanes along its longer side, ``m = ceil(short side /
(2 Rs))``, so that a UAV flying a lane's centre line senses the whole lane; each lane is
cut into ``k`` segments (``k`` grows with the swarm: about ``tasks_per_uav`` segments per
UAV, none shorter than the sensor's diameter). A segment is a *task*; every cell of the
grid belongs to exactly one task, and a task is open while the UAV's own coverage map (its
own sensing and its neighbours' map deltas) has cells of it never seen.

**What a UAV knows of the others.** The payload carries a small table of UAVs — the
sender itself and the freshest others it knows — each with its position, heading, task,
direction, whether it is sweeping, its cost to the task's start, and how old that is.
Every UAV merges the tables it hears (newest entry per UAV wins), so positions and claims
spread over several hops; entries older than ``forget_s`` are dropped (a UAV that went
silent frees its task). A UAV that is sweeping is assumed to keep going along its lane.

**Choice.** When a UAV has no task it runs a greedy auction over the open tasks (both
directions of each): the bidders are itself and every UAV it knows of — a free one from
where it is, a busy one from the end of its current task, after the time it needs to get
there. A bid is the distance to where the sweep starts (the task's first open cell in
that direction) plus a turning penalty (the turn radius times the angles to turn, to head
there and then onto the lane). The cheapest (bidder, task) pair is assigned first, then the
next among the bidders and tasks left, until the UAV itself gets one; so a task that
another UAV is better placed to take — now or once it is done — is left to it, and a
task nobody is near still finds its nearest UAV. Tasks another UAV already claims are
left out, unless this UAV's bid beats the claim; when every open task is claimed, a
claimed one is taken from its other end (the two meet in the middle). A task with fewer
than ``min_open`` open cells is bid on only when no other is open. With ``regret`` > 0
every bid is lowered by that fraction of the nearest other bidder's (off by default: it
did not help). A lane's column counts as open only with at least ``col_min`` open cells
(3); columns with fewer (slivers that the others' flights left, which their later flights
often cover) wait until no column anywhere has that many, or until every task with wider
ones is claimed (1: every open cell counts; what 3 gained: docs/policies/tuning.md). With
``col_min`` ≥ ``min_open`` every task still open has at least ``min_open`` cells until the
slivers' turn, so ``min_open`` acts only then.

**Claims.** A UAV drops its task when another claims it, in the same direction, at a
lower cost (ties: the lower id); claims from opposite ends do not conflict.

**Flight.** Pure pursuit of the lane's centre line: the target is a point a look-ahead
beyond the UAV's projection on the lane (the look-ahead at least ``lookahead`` and the
distance to the lane), in the sweep's direction and no nearer the start than the task's
first open cell; far from the start it aims at a point a look-ahead before it. The
framework's control law (eq. 6) turns it into a turn rate, with the paper's collision
term (eq. 7) added when a neighbour or an obstacle is nearer than ``d_o``. A UAV that is
past the start without sweeping (beside the lane, or facing another way; one on the lane
and facing along it sweeps from where it is) aims at that point before the start too:
aiming a look-ahead beyond its own projection, a UAV that had passed a task's end flew on
along the lane and out of the area while the task stayed open. The switch of target at
the start can make a UAV circle it (it passes the start too far off the lane, turns, and
passes it again), so the flight back has a bound: the UAV flies back on each of the first
``fly_backs`` passes of one task's start without sweeping, and on the next it joins the lane
ahead of itself, as it did before the flight back existed (docs/policies/tuning.md).

**Done.** A task is done when the map holds no open cell of it ahead of the UAV, or when
the UAV reaches the end of the lane's run (a turn radius short of the area's edge, so that
the U-turn that follows stays inside); the next auction follows, which usually gives the
next segment of the same lane (straight ahead) or the neighbouring lane (a U-turn).

Nothing here reads a clock or a global generator; a UAV that restarts with an empty map
sees every task open again and is guided by the others' claims and map deltas. Payloads
that are not this policy's (other policies, other versions) are ignored.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from .api import Context, Decision, Observation, Policy
from .control import collision_term

__all__ = ["SweepPolicy"]

_TAG = "sw2"
# one UAV in the payload's table: id, age (ticks), x, y (m), heading (1/128 of π), task
# (−1: none), direction, sweeping, cost to the task's start (m)
_MAX_COUNT = 1_000_000  # the cell counts of options: more than any lane's column or task holds
_MAX_OPTION = {"lookahead": 1e5, "tasks_per_uav": 1e4, "turn_weight": 1e3, "regret": 1e3, "forget_s": 1e6}
_ENTRY = np.dtype([("id", "<u2"), ("age", "<u2"), ("x", "<i2"), ("y", "<i2"), ("phi", "i1"),
                   ("task", "<i2"), ("dir", "i1"), ("sw", "u1"), ("cost", "<u2")])


def _angle(a: float) -> float:
    return abs(math.remainder(a, math.tau))


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.abs((a + np.pi) % (2.0 * np.pi) - np.pi)


class _Known:
    """What this UAV knows of another: its state at ``tick``."""

    __slots__ = ("cost", "direction", "phi", "sweeping", "task", "tick", "x", "y")

    def __init__(self, tick: int, x: float, y: float, phi: float, task: int, direction: int,
                 sweeping: bool, cost: float) -> None:
        self.tick, self.x, self.y, self.phi = tick, x, y, phi
        self.task, self.direction, self.sweeping, self.cost = task, direction, sweeping, cost


class SweepPolicy(Policy):
    name: ClassVar[str] = "sweep"
    options: ClassVar[dict[str, Any]] = {
        "lookahead": 80.0,  # m: pure-pursuit look-ahead along the lane (at least)
        "tasks_per_uav": 3.0,  # segments per UAV of the swarm (at least one per lane, none shorter than 2 Rs)
        "min_open": 3,  # tasks with fewer open cells wait for the end
        "turn_weight": 1.0,  # × turn radius × angle: the turning part of a task's cost
        "claims": True,  # announce the task in the payload and respect the others' claims
        "auction": True,  # leave tasks to UAVs better placed (the greedy auction)
        "forget_s": 20.0,  # s: what is known of a UAV is dropped after this long unheard
        "regret": 0.0,  # × the nearest other bidder's cost, taken off every bid (0: off)
        "col_min": 3,  # open cells a lane's column needs to be swept; fewer wait for the end (1: off)
        "fly_backs": 3,  # passes of a task's start without sweeping flown back; then it joins ahead
    }

    @classmethod
    def validate_options(cls, o: dict[str, Any]) -> None:
        if not o["lookahead"] > 0:
            raise ValueError(f"lookahead: must be > 0, got {o['lookahead']}")
        if not o["tasks_per_uav"] > 0:
            raise ValueError(f"tasks_per_uav: must be > 0, got {o['tasks_per_uav']}")
        if o["min_open"] < 0:
            raise ValueError(f"min_open: must be >= 0, got {o['min_open']}")
        for key in ("min_open", "col_min", "fly_backs"):
            if o[key] > _MAX_COUNT:
                raise ValueError(f"{key}: must be <= {_MAX_COUNT}, got {o[key]}")
        for key, hi in _MAX_OPTION.items():  # far beyond any use; larger ones overflow a cost or a tick count
            if o[key] > hi:
                raise ValueError(f"{key}: must be <= {hi:g}, got {o[key]:g}")
        if o["col_min"] < 1:
            raise ValueError(f"col_min: must be >= 1, got {o['col_min']}")
        if o["fly_backs"] < 0:
            raise ValueError(f"fly_backs: must be >= 0, got {o['fly_backs']}")
        if o["regret"] < 0:
            raise ValueError(f"regret: must be >= 0, got {o['regret']}")
        if not o["forget_s"] > 0:
            raise ValueError(f"forget_s: must be > 0, got {o['forget_s']}")

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        p, g = ctx.params, ctx.grid
        self.horizontal = p.area_w >= p.area_h  # lanes along the longer side
        long_side, short = (p.area_w, p.area_h) if self.horizontal else (p.area_h, p.area_w)
        n_along, n_across = (g.nx, g.ny) if self.horizontal else (g.ny, g.nx)
        along = (np.arange(n_along) + 0.5) * g.cell  # cell centres along the lanes
        across = (np.arange(n_across) + 0.5) * g.cell
        m = max(1, math.ceil(short / (2.0 * p.Rs) - 1e-9))
        # segments: about tasks_per_uav per UAV, none shorter than the sensor's diameter
        k = max(1, min(math.ceil(ctx.options["tasks_per_uav"] * max(ctx.swarm, 1) / m),
                       max(1, int(long_side // max(2.0 * p.Rs, 2.0 * ctx.options["lookahead"])))))
        self.m, self.k = m, k
        width = short / m
        self.lane_at = (np.arange(m) + 0.5) * width  # lane centre lines (across coordinate)
        self.turn_r = p.v / p.w_max
        # the sweep runs between the ends of the lane, kept a turn radius inside the area
        # (the U-turn at a lane's end stays inside), the segments splitting that run
        self.run_lo = min(self.turn_r, long_side / 2)
        self.run_hi = max(long_side - self.turn_r, long_side / 2)
        self.seg_edges = np.linspace(0.0, long_side, k + 1)
        lane_of = np.minimum((across / width).astype(np.int64), m - 1)
        seg_of = np.clip(np.searchsorted(self.seg_edges, along, side="right") - 1, 0, k - 1)
        self.lane_onehot = (lane_of[None, :] == np.arange(m)[:, None]).astype(np.float64)  # m × n_across
        self.seg_cols = [np.flatnonzero(seg_of == s) for s in range(k)]
        self.seg_onehot = (seg_of[:, None] == np.arange(k)[None, :]).astype(np.float64)  # n_along × k
        self.along = along
        self.n_along, self.n_across = n_along, n_across
        self.n_tasks = m * k
        # each (task, direction) pair: its lane's centre, heading and the end of its run
        t = np.arange(self.n_tasks)
        self.cand_task = np.concatenate([t, t])
        self.cand_dir = np.concatenate([np.ones(self.n_tasks, np.int64), -np.ones(self.n_tasks, np.int64)])
        self.cand_c = self.lane_at[self.cand_task // k]
        self.cand_h = np.where(self.cand_dir > 0, 0.0, math.pi)
        self.task: int | None = None
        self.on_slivers = False  # the task was taken from the slivers (every wider one was claimed)
        self.cost = 0.0
        self.direction = 1
        self.sweeping = False
        self.passes = 0  # times this UAV went past its task's start without sweeping
        self.was_past = False
        self.known: dict[int, _Known] = {}
        self.forget = max(1, round(ctx.options["forget_s"] / p.T))

    # -- geometry ------------------------------------------------------------------------

    def _xy(self, a: float, c: float) -> tuple[float, float]:
        """(along, across) → (x, y)."""
        return (a, c) if self.horizontal else (c, a)

    def _ac(self, x: float, y: float, phi: float) -> tuple[float, float, float]:
        """(x, y, φ) → (along, across, heading in the along/across frame)."""
        return (x, y, phi) if self.horizontal else (y, x, math.pi / 2 - phi)

    def _seg_end(self, task: int, direction: int) -> float:
        seg = task % self.k
        if direction > 0:
            return float(min(self.seg_edges[seg + 1], self.run_hi))
        return float(max(self.seg_edges[seg], self.run_lo))

    def _start_point(self, task: int, first: float, direction: int) -> float:
        seg = task % self.k
        lo, hi = self.seg_edges[seg], self.seg_edges[seg + 1]
        a = first - direction * self.ctx.params.Rs * 0.5  # start a little before the first open cell
        return float(min(max(a, max(lo, self.run_lo) if direction > 0 else lo),
                         hi if direction > 0 else min(hi, self.run_hi)))

    def _costs(self, a: np.ndarray, c: np.ndarray, h: np.ndarray, sa: np.ndarray, lc: np.ndarray,
               lh: np.ndarray) -> np.ndarray:
        """Cost (m) from poses (a, c, h) (column vectors) to sweep starts (sa, lc, lh) (rows)."""
        da, dc = sa - a, lc - c
        dist = np.hypot(da, dc)
        to_start = np.where(dist > 1e-9, np.arctan2(dc, da), h)
        turn = _wrap(to_start - h) + _wrap(lh - to_start)
        uturn = (dist < self.turn_r) & (_wrap(lh - h) > math.pi / 2)  # right there, but facing away
        turn = np.where(uturn, np.maximum(turn, math.pi), turn)
        return np.asarray(dist + self.ctx.options["turn_weight"] * self.turn_r * turn)

    def _cost1(self, a: float, c: float, h: float, sa: float, lc: float, direction: int) -> float:
        lh = 0.0 if direction > 0 else math.pi
        arr = self._costs(np.array([[a]]), np.array([[c]]), np.array([[h]]), np.array([[sa]]),
                          np.array([[lc]]), np.array([[lh]]))
        return float(arr[0, 0])

    # -- what is known of the others ---------------------------------------------------------

    def _hear(self, obs: Observation) -> None:
        me = self.ctx.uav
        for n in obs.neighbours:
            v = n.payload
            if not (isinstance(v, list) and len(v) == 2 and v[0] == _TAG and isinstance(v[1], bytes)
                    and len(v[1]) % _ENTRY.itemsize == 0):
                continue
            sent = obs.tick - n.age_ticks
            rows = np.frombuffer(v[1], dtype=_ENTRY)
            for r in rows:
                j = int(r["id"])
                if j == me:
                    continue
                tick = sent - int(r["age"])
                old = self.known.get(j)
                if old is not None and old.tick >= tick:
                    continue
                task = int(r["task"])
                if not 0 <= task < self.n_tasks:
                    task = -1
                x, y = float(r["x"]), float(r["y"])
                if j == n.uav:
                    x, y = n.x, n.y
                self.known[j] = _Known(tick, x, y, float(r["phi"]) * math.pi / 127.0, task,
                                       1 if int(r["dir"]) >= 0 else -1, bool(r["sw"]), float(r["cost"]))
        for j in [j for j, kn in self.known.items() if obs.tick - kn.tick > self.forget]:
            del self.known[j]
        limit = 4 * max(self.ctx.swarm, 1) + 64  # a peer inventing ids cannot make the auction slow
        if len(self.known) > limit:
            for j, _ in sorted(self.known.items(), key=lambda kv: (kv[1].tick, -kv[0]))[:len(self.known) - limit]:
                del self.known[j]

    def _payload(self, obs: Observation) -> list[Any]:
        cap = max(0, (self.ctx.payload_cap - 16) // _ENTRY.itemsize)
        others = sorted(self.known.items(), key=lambda kv: (-kv[1].tick, kv[0]))[:max(0, cap - 1)]
        rows = np.zeros(1 + len(others), dtype=_ENTRY)

        def put(i: int, j: int, age: int, x: float, y: float, phi: float, task: int, d: int,
                sw: bool, cost: float) -> None:
            rows[i] = (j & 0xFFFF, min(max(age, 0), 0xFFFF), min(max(round(x), -32768), 32767),
                       min(max(round(y), -32768), 32767),
                       max(-127, min(127, round(math.remainder(phi, math.tau) * 127 / math.pi))),
                       task, d, int(sw), round(min(max(cost, 0.0), 65535.0)) if cost == cost else 0)

        put(0, self.ctx.uav, 0, obs.x, obs.y, obs.phi, -1 if self.task is None else self.task,
            self.direction, self.sweeping, 0.0 if self.sweeping else self.cost)
        for i, (j, kn) in enumerate(others, 1):
            put(i, j, obs.tick - kn.tick, kn.x, kn.y, kn.phi, kn.task, kn.direction, kn.sweeping, kn.cost)
        return [_TAG, rows.tobytes()]

    # -- one tick --------------------------------------------------------------------------

    def decide(self, obs: Observation) -> Decision:
        ctx = self.ctx
        opts = ctx.options
        p = ctx.params
        a, c, h = self._ac(obs.x, obs.y, obs.phi)
        self._hear(obs)
        open2d = (obs.coverage == 0).reshape(ctx.grid.ny, ctx.grid.nx)
        if not self.horizontal:
            open2d = open2d.T  # rows: across, columns: along
        lane_open = self.lane_onehot @ open2d  # m × n_along: open cells per lane and column
        all_cols = lane_open > 0
        all_counts = (lane_open @ self.seg_onehot).ravel()  # open cells per task (lane-major)
        wide_cols, wide_counts = all_cols, all_counts
        col_min = opts["col_min"]
        if col_min > 1:  # slivers wait until nothing wider is open
            wide = lane_open >= col_min
            if wide.any():
                wide_cols, wide_counts = wide, (np.where(wide, lane_open, 0.0) @ self.seg_onehot).ravel()
        slivers_wait = wide_cols is not all_cols
        # the columns the task held is swept by: all of them for a task taken from the slivers
        lane_cols = all_cols if self.task is not None and self.on_slivers else wide_cols

        def open_cols(t: int) -> np.ndarray:
            cols = self.seg_cols[t % self.k]
            return self.along[cols[lane_cols[t // self.k, cols]]]

        claims: dict[int, list[tuple[float, int, int, bool]]] = {}
        if opts["claims"]:
            for j, kn in self.known.items():
                if kn.task >= 0:
                    claims.setdefault(kn.task, []).append((kn.cost if not kn.sweeping else 0.0, j,
                                                           kn.direction, kn.sweeping))

        def beaten(t: int, mine: float, direction: int, sweeping: bool, opposite: bool = True) -> bool:
            for cost, j, d, sw in claims.get(t, ()):
                if d != direction and (opposite or (sweeping and sw)):
                    continue  # sweeping towards each other: they meet
                if (cost, j) < (mine, ctx.uav):
                    return True
            return False

        # keep the task while it has open cells ahead, and no one claims it more cheaply
        if self.task is not None:
            t = self.task
            ahead = open_cols(t)
            if self.sweeping:
                ahead = ahead[(ahead - a) * self.direction > -p.Rs * 0.5]
                end = self.run_hi if self.direction > 0 else self.run_lo
                if (a - end) * self.direction >= 0:  # at the run's end: turn now, the U-turn stays inside
                    ahead = ahead[:0]
            if ahead.size == 0:
                self.task = None
            else:
                first = float(ahead.min() if self.direction > 0 else ahead.max())
                sa = self._start_point(t, first, self.direction)
                self.cost = 0.0 if self.sweeping else self._cost1(a, c, h, sa, float(self.lane_at[t // self.k]),
                                                                  self.direction)
                if beaten(t, self.cost, self.direction, self.sweeping):
                    self.task = None
            if self.task is None:
                self.sweeping = False
        if self.task is None:
            self.on_slivers = False
            lane_cols = wide_cols
            self._choose(obs, a, c, h, wide_counts, wide_cols, beaten)
            if self.task is None and slivers_wait:  # every wider task is taken: the slivers, then
                lane_cols = all_cols
                self._choose(obs, a, c, h, all_counts, all_cols, beaten)
                self.on_slivers = self.task is not None
        if self.task is None:  # nothing open that is not claimed: loiter towards the centre
            cx, cy = p.area_w / 2, p.area_h / 2
            return Decision(heading=self._avoid(obs, math.atan2(cy - obs.y, cx - obs.x)), target=(cx, cy),
                            payload=self._payload(obs) if opts["claims"] else None)

        t, direction = self.task, self.direction
        lane_c = float(self.lane_at[t // self.k])
        cols = open_cols(t)
        first = float(cols.min() if direction > 0 else cols.max()) if cols.size else self._seg_end(t, -direction)
        start = self._start_point(t, first, direction)
        if not self.sweeping and abs(c - lane_c) < p.Rs * 0.5 and (a - start) * direction >= -self.turn_r \
                and _angle((0.0 if direction > 0 else math.pi) - h) < math.pi / 3:
            self.sweeping = True
            self.cost = 0.0
        look = max(opts["lookahead"], abs(c - lane_c))
        s = (a - start) * direction  # progress past the start
        past = not self.sweeping and s > 0.0
        if past and not self.was_past:
            self.passes += 1
        self.was_past = past
        if self.sweeping:
            prog = max(s, 0.0) + look
        elif past and self.passes <= opts["fly_backs"]:  # past the start, not sweeping (beside the
            prog = -look  # lane or facing away): back to a point before the start, not on along it
        else:  # before the start; or past it too often: join the lane ahead
            prog = max(s + look, -look)
        tx, ty = self._xy(start + direction * prog, lane_c)
        heading = math.atan2(ty - obs.y, tx - obs.x)
        return Decision(heading=self._avoid(obs, heading), target=(tx, ty),
                        payload=self._payload(obs) if opts["claims"] else None)

    def _choose(self, obs: Observation, a: float, c: float, h: float, counts: np.ndarray,
                lane_cols: np.ndarray, beaten: Any) -> None:
        ctx = self.ctx
        opts = ctx.options
        v = ctx.params.v
        min_open = opts["min_open"] if (counts >= opts["min_open"]).any() else 1
        ok = counts >= max(min_open, 1)
        if not ok.any():
            return
        # the start of each (task, direction): the first open column in that direction
        n = self.n_tasks
        sa = np.zeros(2 * n)
        for ti in np.flatnonzero(ok):
            t = int(ti)
            cols = self.seg_cols[t % self.k]
            al = self.along[cols[lane_cols[t // self.k, cols]]]
            sa[t] = self._start_point(t, float(al.min()), 1)
            sa[n + t] = self._start_point(t, float(al.max()), -1)
        cand = np.flatnonzero(np.concatenate([ok, ok]))
        my = self._costs(np.array([[a]]), np.array([[c]]), np.array([[h]]), sa[cand][None, :],
                         self.cand_c[cand][None, :], self.cand_h[cand][None, :])[0]
        free = np.array([not beaten(int(self.cand_task[i]), float(my[q]), int(self.cand_dir[i]), False, False)
                         for q, i in enumerate(cand)], dtype=bool)
        if not free.any():  # the end: help one of the others, from the other end of its task
            free = np.array([not beaten(int(self.cand_task[i]), float(my[q]), int(self.cand_dir[i]), False, True)
                             for q, i in enumerate(cand)], dtype=bool)
            if not free.any():
                return
        cand, my = cand[free], my[free]
        best = int(np.argmin(my))
        if opts["auction"] and self.known:
            # the others as bidders: a free one from where it is, a busy one from the end of its task
            pa, pc, ph, p0 = [], [], [], []
            busy_tasks = set()
            for kn in self.known.values():
                age_m = (obs.tick - kn.tick) * ctx.params.T * v
                ka, kc, kh = self._ac(kn.x, kn.y, kn.phi)
                if 0 <= kn.task < n:
                    d = kn.direction
                    end = self._seg_end(kn.task, d)
                    lane_c = float(self.lane_at[kn.task // self.k])
                    if kn.sweeping:
                        rest = max(abs(end - ka) - age_m, 0.0)
                    else:
                        seg = kn.task % self.k
                        rest = max(kn.cost - age_m, 0.0) + float(self.seg_edges[seg + 1] - self.seg_edges[seg])
                    pa.append(end)
                    pc.append(lane_c)
                    ph.append(0.0 if d > 0 else math.pi)
                    p0.append(rest)
                    busy_tasks.add(kn.task)
                else:
                    pa.append(ka)
                    pc.append(kc)
                    ph.append(kh)
                    p0.append(0.0)
            others = self._costs(np.array(pa)[:, None], np.array(pc)[:, None], np.array(ph)[:, None],
                                 sa[cand][None, :], self.cand_c[cand][None, :], self.cand_h[cand][None, :])
            others += np.array(p0)[:, None]
            allc = np.vstack([my[None, :], others])  # row 0: this UAV
            lam = opts["regret"]
            if lam > 0 and allc.shape[0] > 1:  # a task nobody else is near counts as cheaper
                two = np.partition(allc, 1, axis=0)[:2]
                second = np.where(allc <= two[0][None, :], two[1][None, :], two[0][None, :])
                allc = allc - lam * second
            order = np.argsort(allc, axis=None, kind="stable")
            rows_used = np.zeros(allc.shape[0], dtype=bool)
            tasks_used: set[int] = set()
            ncols = allc.shape[1]
            for flat in order:
                r, q = divmod(int(flat), ncols)
                if rows_used[r]:
                    continue
                t = int(self.cand_task[cand[q]])
                if t in tasks_used:
                    continue
                if r == 0:
                    best = q
                    break
                rows_used[r] = True
                tasks_used.add(t)
                if rows_used[1:].all():  # every other bidder has one: the cheapest left is ours
                    left = [qq for qq in range(ncols) if int(self.cand_task[cand[qq]]) not in tasks_used]
                    if left:
                        best = min(left, key=lambda qq: float(my[qq]))
                    break
        i = int(cand[best])
        self.task, self.direction, self.cost = int(self.cand_task[i]), int(self.cand_dir[i]), float(my[best])
        self.sweeping = False
        self.passes, self.was_past = 0, False

    def _avoid(self, obs: Observation, heading: float) -> float:
        """The heading with the paper's collision term (eq. 7) added when something is near."""
        p = self.ctx.params
        eo = collision_term((obs.x, obs.y), [(n.x, n.y) for n in obs.neighbours], self.ctx.obstacles, p.d_o)
        if eo == (0.0, 0.0):
            return heading
        dx = math.cos(heading) + p.k_o * eo[0] / max(p.k_s, 1e-9)
        dy = math.sin(heading) + p.k_o * eo[1] / max(p.k_s, 1e-9)
        return math.atan2(dy, dx)
