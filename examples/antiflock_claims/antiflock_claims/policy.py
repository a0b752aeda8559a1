"""UAVs that announce the cell they are heading for, so that the others go elsewhere.

Written, as any plug-in would be, against ``antiflock_agents.api`` only. Each tick the UAV
keeps its target cell while its map still has it uncovered; otherwise it picks the open cell
(never seen covered on its map) that costs least to reach — its distance plus the turn to
face it, times the turn radius — among those farther than ``keep_out`` metres from every
cell its neighbours announced. It announces its target as its payload, ``[cell index]``,
and steers to it by the framework's control law (``Decision(target=…)``). Payloads that are
not a one-element list of a valid cell index (other policies' messages) are ignored.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from antiflock_agents.api import Context, Decision, Observation, Policy


class ClaimPolicy(Policy):
    name: ClassVar[str] = "claims"
    options: ClassVar[dict[str, Any]] = {
        "keep_out": 300.0,  # metres around a neighbour's announced cell that this UAV leaves alone
        "beyond": 1.0,  # candidate cells lie farther than beyond × Rs (nearer ones are being sensed)
    }

    @classmethod
    def validate_options(cls, options: dict[str, Any]) -> None:
        if options["keep_out"] < 0:
            raise ValueError(f"keep_out: must be >= 0, got {options['keep_out']}")

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.target: int | None = None
        self.turn_radius = ctx.params.v / ctx.params.w_max

    def _claims(self, obs: Observation) -> list[int]:
        size = self.ctx.grid.size
        out = []
        for n in obs.neighbours:
            v = n.payload
            if isinstance(v, list) and len(v) == 1 and type(v[0]) is int and 0 <= v[0] < size:
                out.append(v[0])
        return out

    def decide(self, obs: Observation) -> Decision:
        g, p, o = self.ctx.grid, self.ctx.params, self.ctx.options
        open_cells = obs.coverage == 0
        if self.target is None or not open_cells[self.target]:
            dx, dy = g.cx - obs.x, g.cy - obs.y
            dist = np.hypot(dx, dy)
            turn = np.abs(np.remainder(np.arctan2(dy, dx) - obs.phi + math.pi, 2 * math.pi) - math.pi)
            cost = dist + self.turn_radius * turn
            allowed = open_cells & (dist > o["beyond"] * p.Rs)
            for c in self._claims(obs):
                allowed &= np.hypot(g.cx - g.cx[c], g.cy - g.cy[c]) > o["keep_out"]
            if not allowed.any():
                allowed = open_cells
            self.target = int(np.argmin(np.where(allowed, cost, np.inf))) if allowed.any() else None
        if self.target is None:  # everything seen: circle the centre
            return Decision(target=(p.area_w / 2, p.area_h / 2))
        return Decision(target=(float(g.cx[self.target]), float(g.cy[self.target])), payload=[self.target])
