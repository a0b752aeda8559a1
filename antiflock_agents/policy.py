"""Policies: what turns an observation into a turn-rate command.

Every policy implements :class:`Policy` — ``decide(obs) -> Command`` — and keeps its
own small state (the current target, a seeded ``numpy.random.Generator``). None does
I/O or reads a clock.

``antiflock``
    The paper: eq. 16 (eq. 11 with boundary processing off), target by eqs. 12–14. With
    ``params.safe`` its turn rate goes through :class:`~antiflock_agents.safety.SafetyFilter`
    (committed escape circles, docs/safety.md) and targets near obstacles are excluded.
``random``
    The random-search baseline of §4.1, which the paper does not define. Ours: a
    random-waypoint search. The UAV draws a target cell uniformly from the grid with
    its own generator and steers to it with the same control law *without* the
    decentering term and the coverage map (η^d = k_o η^o + k_s η^s + k_b η^b); when the
    target falls under its sensor disk it draws the next one. It shares the map (so
    the map is still exchanged and measured) but never consults it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import numpy.typing as npt

from .control import (
    ZERO,
    boundary_term,
    collision_term,
    decentering_term,
    desired_direction,
    selfish_term,
    signed_angle,
    turn_rate,
)
from .errors import ConfigError
from .geometry import Grid, Obstacle
from .params import Params
from .safety import SafetyFilter
from .targets import select_target

__all__ = [
    "POLICIES",
    "AntiFlockPolicy",
    "Command",
    "NeighbourView",
    "Observation",
    "Policy",
    "RandomSearchPolicy",
    "make_policy",
]


@dataclass(frozen=True, slots=True)
class NeighbourView:
    """A neighbour as this UAV heard it: the pose it broadcast and how old that is."""

    uav: int
    x: float
    y: float
    phi: float
    age_ticks: int
    w: float = 0.0  # the command it answered with (its next pose follows from eq. 1)
    side: int = 0  # its committed escape circle: +1 left, −1 right, 0 none (docs/safety.md)


@dataclass(frozen=True, slots=True)
class Observation:
    tick: int
    x: float
    y: float
    phi: float
    neighbours: tuple[NeighbourView, ...]
    stamps: npt.NDArray[np.uint32]  # the UAV's own coverage map (read it, do not write)
    # safe policy: neighbours silent for longer than the hold but within ``safe_hold``
    silent: tuple[NeighbourView, ...] = ()


@dataclass(frozen=True, slots=True)
class Command:
    w: float
    target_x: float
    target_y: float
    side: int = 0  # safe policy: the committed escape circle, broadcast in the beacon


class Policy(Protocol):
    name: ClassVar[str]

    def decide(self, obs: Observation) -> Command: ...


class AntiFlockPolicy:
    name: ClassVar[str] = "antiflock"

    def __init__(self, params: Params, grid: Grid, obstacles: Sequence[Obstacle]) -> None:
        self.params = params
        self.grid = grid
        self.obstacles = tuple(obstacles)
        self.target: tuple[float, float] | None = None
        self.safety: SafetyFilter | None = None
        self.excluded: npt.NDArray[np.bool_] | None = None
        if params.safe:
            self.safety = SafetyFilter(params, self.obstacles)
            # never choose a target inside an obstacle (inflated by the clearance)
            ex = np.zeros(grid.size, dtype=bool)
            for ob in self.obstacles:
                ex |= ob.contains_many(grid.cx, grid.cy)
                for i in np.flatnonzero(~ex):
                    sx, sy = ob.nearest_surface_point(float(grid.cx[i]), float(grid.cy[i]))
                    if math.hypot(grid.cx[i] - sx, grid.cy[i] - sy) < params.clearance:
                        ex[i] = True
            self.excluded = ex

    def decide(self, obs: Observation) -> Command:
        p = self.params
        pos = (obs.x, obs.y)
        nbrs = [(n.x, n.y) for n in obs.neighbours]
        prev = self.target if self.target is not None else pos
        cell = select_target(p, self.grid, obs.stamps, obs.tick, obs.x, obs.y, obs.phi, prev, nbrs, self.excluded)
        self.target = (float(self.grid.cx[cell]), float(self.grid.cy[cell]))
        eta_o = collision_term(pos, nbrs, self.obstacles, p.d_o)
        eta_c = decentering_term(pos, nbrs, p.d_c)
        eta_s = selfish_term(pos, self.target)
        eta_b = boundary_term(p, pos) if p.boundary else ZERO
        d = desired_direction(p, eta_o, eta_c, eta_s, eta_b)
        w = turn_rate(p, signed_angle(obs.phi, d))
        if self.safety is not None:
            w = self.safety.filter(obs.x, obs.y, obs.phi, w, obs.neighbours + obs.silent, obs.tick)
            return Command(w, *self.target, side=self.safety.side)
        return Command(w, *self.target)


class RandomSearchPolicy:
    name: ClassVar[str] = "random"

    def __init__(self, params: Params, grid: Grid, obstacles: Sequence[Obstacle],
                 rng: np.random.Generator) -> None:
        self.params = params
        self.grid = grid
        self.obstacles = tuple(obstacles)
        self.rng = rng
        self.target: tuple[float, float] | None = None

    def decide(self, obs: Observation) -> Command:
        p = self.params
        pos = (obs.x, obs.y)
        rs2 = p.Rs * p.Rs
        while self.target is None or (self.target[0] - obs.x) ** 2 + (self.target[1] - obs.y) ** 2 < rs2:
            cell = int(self.rng.integers(self.grid.size))
            self.target = (float(self.grid.cx[cell]), float(self.grid.cy[cell]))
        nbrs = [(n.x, n.y) for n in obs.neighbours]
        eta_o = collision_term(pos, nbrs, self.obstacles, p.d_o)
        eta_s = selfish_term(pos, self.target)
        eta_b = boundary_term(p, pos) if p.boundary else ZERO
        d = desired_direction(p, eta_o, ZERO, eta_s, eta_b)
        return Command(turn_rate(p, signed_angle(obs.phi, d)), *self.target)


POLICIES = ("antiflock", "random")


def make_policy(name: str, params: Params, grid: Grid, obstacles: Sequence[Obstacle],
                rng: np.random.Generator) -> Policy:
    if name == "antiflock":
        return AntiFlockPolicy(params, grid, obstacles)
    if name == "random":
        return RandomSearchPolicy(params, grid, obstacles, rng)
    raise ConfigError("policy", f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
