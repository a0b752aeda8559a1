"""The public agent API: write one class, and it flies wherever antiflock flies.

A *policy* is the decision logic of one UAV. The framework calls it once per tick with
what that UAV knows, and flies what it returns. The same class runs unchanged in the
single-process engine, as its own agent process over Zenoh, and across machines; its
broadcasts go through the simulated radio (range, latency, loss, bandwidth) like every
other beacon, and in lockstep both engines give bit-identical trajectories. docs/api.md
has the whole contract and a worked example.

.. code-block:: python

    from antiflock_agents.api import Decision, Observation, Policy

    class Circle(Policy):
        name = "circle"
        options = {"rate": 0.1}  # its parameters, with their defaults

        def decide(self, obs: Observation) -> Decision:
            return Decision(w=self.ctx.options["rate"])

The lifecycle, per UAV process (or per UAV in the single-process engine):

``start(ctx)``
    once, before the first decision, with the :class:`Context`: the UAV's id, the mission's
    parameters and geometry, the policy's options and its own seeded generator.
    ``ctx.restarted`` is true when the UAV's process was restarted after a crash (its memory,
    map included, starts empty). The base class keeps ``ctx`` as ``self.ctx``.
``decide(obs) -> Decision``
    once per tick, with the :class:`Observation`. Must be a pure function of what the policy
    was given (no clock, no global random state, no I/O): that is what makes a seeded run
    replay exactly. ``antiflock policy check`` verifies it.
``finish(reason)``
    once when the run ends for this UAV (``reason``: the run's end reason, or why the agent
    left). Not called when the process is killed.

A :class:`Decision` steers by exactly one of a turn rate ``w`` (rad/s, clamped to
±``w_max``), a ``heading`` (rad) or a ``target`` point; the framework's control law (eq. 6)
turns a heading or target into a turn rate. ``payload`` is broadcast in the UAV's next
beacon: any msgpack-able value (None, bools, integers, finite floats, strings, bytes, lists,
maps with string or integer keys), at most ``params.payload_cap`` bytes encoded. Neighbours
receive it as :attr:`Neighbour.payload`. With ``params.safe`` the framework's safety
filter (docs/safety.md) wraps whatever the policy decides.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from .control import signed_angle, turn_rate
from .geometry import Grid, Obstacle
from .params import Params

__all__ = ["Context", "Decision", "Neighbour", "Observation", "Policy", "heading_to", "steer", "steer_to"]


@dataclass(frozen=True, slots=True)
class Neighbour:
    """A neighbour as this UAV heard it: the pose it broadcast, how many ticks old that is,
    the turn rate it answered with (its next pose follows from eq. 1), its committed escape
    circle (``side``: +1 left, −1 right, 0 none; safe flight) and its custom payload (None:
    it sent none, or what it sent was rejected)."""

    uav: int
    x: float
    y: float
    phi: float
    age_ticks: int
    w: float = 0.0
    side: int = 0
    payload: Any = None


@dataclass(frozen=True, slots=True)
class Observation:
    """What a UAV knows at a tick.

    ``coverage`` is its own coverage map, flat and row-major (cell ``r * nx + c`` has its
    centre at ``ctx.grid.cx[i], ctx.grid.cy[i]``): 0 for a cell it never saw covered,
    ``k + 1`` for a cell last seen at tick ``k`` (by itself or, through the map exchange, by
    another UAV). It is read-only: the framework owns it. ``neighbours`` are the UAVs heard
    within ``params.neighbour_hold`` seconds, in id order; ``silent`` (safe flight only) are
    those heard earlier, within ``params.safe_hold``."""

    tick: int
    time_s: float
    x: float
    y: float
    phi: float
    neighbours: tuple[Neighbour, ...]
    coverage: npt.NDArray[np.uint32]
    silent: tuple[Neighbour, ...] = ()


@dataclass(frozen=True, slots=True)
class Decision:
    """What the UAV does this tick: steer by exactly one of ``w``, ``heading`` or ``target``
    (``target`` may also be given with ``w`` or ``heading``: it is then only recorded, as the
    point the UAV is heading for), and optionally broadcast ``payload``."""

    w: float | None = None
    heading: float | None = None
    target: tuple[float, float] | None = None
    payload: Any = None


@dataclass(frozen=True, slots=True)
class Context:
    """What a policy is given once, at ``start``."""

    uav: int  # this UAV's id
    params: Params  # the mission's parameters (area, speeds, ranges, gains, caps)
    grid: Grid  # the coverage grid: nx, ny, cell, and the cell centres cx, cy
    obstacles: tuple[Obstacle, ...]  # the mission's obstacles (contains, nearest_surface_point, …)
    rng: np.random.Generator  # this UAV's own seeded stream: the only randomness to use
    options: Mapping[str, Any] = field(default_factory=dict)  # the policy's options (defaults + scenario)
    swarm: int = 1  # UAVs the mission starts with (ids 0 … swarm − 1; spawns add more)
    tick: int = 0  # the tick of the first decision
    restarted: bool = False  # a restart after a crash: this process starts with an empty memory

    @property
    def payload_cap(self) -> int:
        """The most bytes a payload may take, encoded (``params.payload_cap``)."""
        return int(self.params.payload_cap)


class Policy:
    """Base class of a policy (optional: any class with ``decide`` will do, ``start`` and
    ``finish`` are called when present). ``name`` is how runs record it; ``options`` are its
    parameters with their defaults — a scenario may set them in ``[policy.NAME]``, checked
    against these defaults' types."""

    name: ClassVar[str] = ""
    options: ClassVar[Mapping[str, Any]] = {}
    ctx: Context

    def start(self, ctx: Context) -> None:
        self.ctx = ctx

    def decide(self, obs: Observation) -> Decision:
        raise NotImplementedError

    def finish(self, reason: str) -> None:
        return None


def heading_to(x: float, y: float, tx: float, ty: float) -> float:
    """The heading (rad) from (x, y) towards (tx, ty)."""
    return math.atan2(ty - y, tx - x)


def steer(params: Params, phi: float, heading: float) -> float:
    """The turn rate the framework's control law (eqs. 5–6) gives to turn from ``phi``
    towards ``heading``: ``clamp(k_w θ, ±w_max)`` with θ the signed angle between them."""
    return turn_rate(params, signed_angle(phi, (math.cos(heading), math.sin(heading))))


def steer_to(params: Params, x: float, y: float, phi: float, tx: float, ty: float) -> float:
    """The turn rate that turns a UAV at (x, y) heading ``phi`` towards (tx, ty) (0 when it
    is there)."""
    return turn_rate(params, signed_angle(phi, (tx - x, ty - y)))
