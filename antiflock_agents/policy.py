"""The built-in policies, written on the public API (:mod:`antiflock_agents.api`), and the
one place that turns a policy's name into its class.

``antiflock``
    The paper: eq. 16 (eq. 11 with boundary processing off), target by eqs. 12–14. With
    ``params.safe`` targets near obstacles are excluded (the safety filter itself wraps
    every policy: :class:`~antiflock_agents.core.AgentCore`).
``random``
    The random-search baseline of §4.1, which the paper does not define. Ours: a
    random-waypoint search. The UAV draws a target cell uniformly from the grid with
    its own generator and steers to it with the same control law *without* the
    decentering term and the coverage map (η^d = k_o η^o + k_s η^s + k_b η^b); when the
    target falls under its sensor disk it draws the next one. It shares the map (so
    the map is still exchanged and measured) but never consults it.
``sweep``
    Lanes swept in turn, claimed through the custom payload (:mod:`antiflock_agents.sweep`).

Names (:func:`load_policy`): a built-in name above; ``package.module:Class`` (the class is
imported from an importable module); or the name of an entry point in the group
``antiflock.policies`` of an installed package (``[project.entry-points."antiflock.policies"]
my_policy = "my_pkg.policy:MyPolicy"``). Every agent process loads its class by the same
name, so a plug-in must be installed wherever its UAVs run.
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import importlib.metadata

from .api import Context, Decision, Observation, Policy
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
from .targets import select_target

__all__ = ["BUILTIN", "ENTRY_POINTS", "MAX_INT", "AntiFlockPolicy", "RandomSearchPolicy", "check_options",
           "known_policies", "load_policy", "policy_name_problem"]

ENTRY_POINTS = "antiflock.policies"


def excluded_cells(ctx: Context) -> npt.NDArray[np.bool_]:
    """Cells inside an obstacle or closer to one than ``params.clearance``: targets a safe
    UAV should not choose."""
    grid, clearance = ctx.grid, ctx.params.clearance
    ex = np.zeros(grid.size, dtype=bool)
    for ob in ctx.obstacles:
        ex |= ob.contains_many(grid.cx, grid.cy)
        for i in np.flatnonzero(~ex):
            sx, sy = ob.nearest_surface_point(float(grid.cx[i]), float(grid.cy[i]))
            if math.hypot(grid.cx[i] - sx, grid.cy[i] - sy) < clearance:
                ex[i] = True
    return ex


class AntiFlockPolicy(Policy):
    name: ClassVar[str] = "antiflock"

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.target: tuple[float, float] | None = None
        # safe flight: never choose a target inside an obstacle (inflated by the clearance)
        self.excluded = excluded_cells(ctx) if ctx.params.safe else None

    def decide(self, obs: Observation) -> Decision:
        ctx = self.ctx
        p, grid = ctx.params, ctx.grid
        pos = (obs.x, obs.y)
        nbrs = [(n.x, n.y) for n in obs.neighbours]
        prev = self.target if self.target is not None else pos
        cell = select_target(p, grid, obs.coverage, obs.tick, obs.x, obs.y, obs.phi, prev, nbrs, self.excluded)
        self.target = (float(grid.cx[cell]), float(grid.cy[cell]))
        eta_o = collision_term(pos, nbrs, ctx.obstacles, p.d_o)
        eta_c = decentering_term(pos, nbrs, p.d_c)
        eta_s = selfish_term(pos, self.target)
        eta_b = boundary_term(p, pos) if p.boundary else ZERO
        d = desired_direction(p, eta_o, eta_c, eta_s, eta_b)
        return Decision(w=turn_rate(p, signed_angle(obs.phi, d)), target=self.target)


class RandomSearchPolicy(Policy):
    name: ClassVar[str] = "random"

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.target: tuple[float, float] | None = None

    def decide(self, obs: Observation) -> Decision:
        ctx = self.ctx
        p, grid = ctx.params, ctx.grid
        pos = (obs.x, obs.y)
        rs2 = p.Rs * p.Rs
        while self.target is None or (self.target[0] - obs.x) ** 2 + (self.target[1] - obs.y) ** 2 < rs2:
            cell = int(ctx.rng.integers(grid.size))
            self.target = (float(grid.cx[cell]), float(grid.cy[cell]))
        nbrs = [(n.x, n.y) for n in obs.neighbours]
        eta_o = collision_term(pos, nbrs, ctx.obstacles, p.d_o)
        eta_s = selfish_term(pos, self.target)
        eta_b = boundary_term(p, pos) if p.boundary else ZERO
        d = desired_direction(p, eta_o, ZERO, eta_s, eta_b)
        return Decision(w=turn_rate(p, signed_angle(obs.phi, d)), target=self.target)


def _builtin() -> dict[str, type]:
    from .sweep import SweepPolicy  # a built-in written, like a plug-in, on the public API only

    return {"antiflock": AntiFlockPolicy, "random": RandomSearchPolicy, "sweep": SweepPolicy}


BUILTIN = ("antiflock", "random", "sweep")
_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
_EP_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}")


def policy_name_problem(name: Any) -> str | None:
    """Why ``name`` cannot name a policy (None: it can), without importing anything: a
    world need not have a plug-in installed to run a mission whose agents use it."""
    if not isinstance(name, str) or not name:
        return "must be a policy name (a string)"
    if len(name) > 200:
        return "is longer than 200 characters"
    if ":" in name:
        module, _, attr = name.partition(":")
        if not _DOTTED.fullmatch(module) or not _DOTTED.fullmatch(attr):
            return f"{name!r:.60} is not package.module:Class"
        return None
    if not _EP_NAME.fullmatch(name):
        return f"{name!r:.60} is neither a built-in policy ({', '.join(BUILTIN)}), package.module:Class, " \
               f"nor an entry-point name"
    return None


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    import importlib.metadata  # here: 25 ms of every agent's start-up, needed only for a plug-in

    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINTS)}


def known_policies() -> list[str]:
    """The built-in policies and those installed packages declare as entry points."""
    return [*BUILTIN, *sorted(set(_entry_points()) - set(BUILTIN))]


def load_policy(name: str) -> type:
    """The class a policy name stands for, checked: it can be built without arguments and
    has a ``decide`` method; its ``options`` are a mapping of names to defaults. A problem
    is one ``ConfigError`` naming the policy."""
    problem = policy_name_problem(name)
    if problem:
        raise ConfigError("policy", problem)
    where = f"policy {name!r}"
    if name in BUILTIN:
        cls: Any = _builtin()[name]
    elif ":" in name:
        module, _, attr = name.partition(":")
        try:
            obj: Any = importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError("policy", f"{where}: cannot import module {module!r} ({exc})") from None
        except Exception as exc:  # the plug-in's own import-time error, reported, not hidden
            raise ConfigError("policy", f"{where}: importing {module!r} failed: {type(exc).__name__}: {exc}") \
                from None
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ConfigError("policy", f"{where}: module {module!r} has no {attr!r}")
            obj = getattr(obj, part)
        cls = obj
    else:
        eps = _entry_points()
        if name not in eps:
            raise ConfigError("policy", f"unknown policy {name!r} (known: {', '.join(known_policies())}; "
                                        f"or give package.module:Class)")
        try:
            cls = eps[name].load()
        except Exception as exc:
            raise ConfigError("policy", f"{where}: its entry point {eps[name].value!r} does not load "
                                        f"({type(exc).__name__}: {exc})") from None
    if not isinstance(cls, type):
        raise ConfigError("policy", f"{where} is a {type(cls).__name__}, not a class")
    if not callable(getattr(cls, "decide", None)) or getattr(cls, "decide", None) is Policy.decide:
        raise ConfigError("policy", f"{where}: class {cls.__name__} has no decide(obs) method")
    for hook in ("start", "finish"):
        if hasattr(cls, hook) and not callable(getattr(cls, hook)):
            raise ConfigError("policy", f"{where}: {cls.__name__}.{hook} is not a method")
    options = getattr(cls, "options", {})
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        raise ConfigError("policy", f"{where}: {cls.__name__}.options must map option names to defaults")
    return cls


_OPTION_TYPES = (bool, int, float, str)
#: the largest integer a policy option (and a number setting given as an integer) may be:
#: what NumPy's int64 holds, far beyond any use
MAX_INT = 2**63 - 1


def check_options(name: str, cls: type, given: Mapping[str, Any] | None, where: str = "policy") -> dict[str, Any]:
    """The options a policy runs with: its defaults, overlaid by ``given`` (a scenario's
    ``[policy.NAME]`` table), each checked against its default's type (an integer may stand
    for a float; numbers must be finite). ``ConfigError("policy.NAME.key", reason)``."""
    defaults: Mapping[str, Any] = getattr(cls, "options", {})
    out = dict(defaults)
    for key, value in (given or {}).items():
        field = f"{where}.{name}.{key}"
        if key not in defaults:
            known = ", ".join(sorted(defaults)) or "none"
            raise ConfigError(field, f"unknown option of policy {name!r} (its options: {known})")
        default = defaults[key]
        if isinstance(default, bool) or not isinstance(default, _OPTION_TYPES):
            ok = type(value) is type(default)
        elif isinstance(default, float):
            ok = type(value) in (int, float)
        else:
            ok = type(value) is type(default)
        if type(value) is int and abs(value) > MAX_INT:  # beyond numpy's int64 (and, far on, a float)
            raise ConfigError(field, f"must be an integer within ±{MAX_INT}, got one of {value.bit_length()} bits")
        if not ok:
            raise ConfigError(field, f"must be {type(default).__name__} like its default {default!r:.40}, "
                                     f"got {value!r:.40}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(field, f"must be finite, got {value!r}")
        out[key] = float(value) if isinstance(default, float) else value
    validate = getattr(cls, "validate_options", None)
    if callable(validate):
        try:
            validate(out)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{where}.{name}", str(exc)[:200]) from None
    return out
