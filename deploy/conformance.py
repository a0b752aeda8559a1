"""The conformance kit: does a policy keep the agent API's contract?

``antiflock policy check NAME`` and, from a user's own tests, :func:`assert_conforms`
(``check_policy`` returns the :class:`Report`). Each property is checked by flying small
missions in the single-process engine (a 600 m square, a few UAVs, 30 s) with the policy
under test, and fails with its name and what was seen:

``first decision``
    the class loads, takes its options, and answers a first tick with a valid Decision.
``deterministic for a seed``
    two runs of the same mission give identical decisions (turn rates, targets, payloads).
``no wall clock or global random state``
    a third run, with Python's and numpy's global generators seeded differently and the
    clocks of ``time`` moved and running at another rate, gives the same decisions too.
``no neighbours``
    a lone UAV flies 30 s and senses new ground (over 40 % of the square).
``stale and silent neighbours``
    neighbours heard late (a 1 s radio latency, 30 % loss), one frozen for 10 s and one
    killed, and one speaking another policy's payloads (any shape the schema allows).
``restart from an empty map``
    a UAV restarted mid-mission (``ctx.restarted``, an empty map) among others that have
    flown since the start.
``a UAV at the area's edge``
    a lone UAV starting in a corner, heading out, is back inside, and outside for at most
    twice the time of a full-rate U-turn (2π / w_max: 31 s at the paper's values) in 90 s.
``payload within the cap``
    no payload was refused (over ``params.payload_cap``, or not sendable) in any run.
``decision time``
    the median and 99th percentile of ``decide`` over every run, against a budget (p99).

A property that needs a run the policy could not fly (it raised) fails with the error.

What the kit cannot see: state shared between a policy's instances (module-level or class
variables written at run time) — all its missions run in one process, where the UAVs'
instances share such state as they would not across agent processes; and a policy that
behaves differently only at sizes or in areas other than the kit's. A plug-in's own tests
should fly it once on the distributed engine too (tests/test_example_plugin.py does).
"""

from __future__ import annotations

import contextlib
import math
import random
import statistics
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import msgpack
import numpy as np

from antiflock_agents.api import Decision, Observation, Policy
from antiflock_agents.core import check_policies
from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import Event, MissionSpec, RadioConfig
from antiflock_agents.params import Params

__all__ = ["CHECKS", "Chatter", "CheckResult", "Report", "assert_conforms", "check_policy"]

CHECKS = ("first decision", "deterministic for a seed", "no wall clock or global random state", "no neighbours",
          "stale and silent neighbours", "restart from an empty map", "a UAV at the area's edge",
          "payload within the cap", "decision time")

_clock = time.perf_counter  # the kit's own clock, taken before any run can move it


@dataclass(frozen=True, slots=True)
class CheckResult:
    name: str
    ok: bool
    detail: str = ""


@dataclass(slots=True)
class Report:
    policy: str
    results: list[CheckResult] = field(default_factory=list)
    decision_ms_median: float | None = None
    decision_ms_p99: float | None = None
    budget_ms: float = 10.0

    @property
    def ok(self) -> bool:
        return bool(self.results) and all(r.ok for r in self.results)

    @property
    def failed(self) -> list[str]:
        return [r.name for r in self.results if not r.ok]

    def format(self) -> str:
        lines = [f"policy {self.policy}: " + ("conforms" if self.ok else f"FAILS {', '.join(self.failed)}")]
        for r in self.results:
            lines.append(f"  {'ok  ' if r.ok else 'FAIL'}  {r.name}" + (f": {r.detail}" if r.detail else ""))
        return "\n".join(lines)


class Chatter(Policy):
    """A neighbour that speaks another policy's language: payloads of every shape the schema
    allows (numbers, strings, maps, nested lists, bytes, None), flying a slow circle."""

    name = "chatter"
    SHAPES: tuple[Any, ...] = (None, 7, -1.5, "x" * 40, b"\x00\x01", [1, [2, [3, []]]], {"task": "t", "cost": None},
                               {1: 2}, [0.0, 1e300], True, [[], {}], "", 2**63 - 1)

    def decide(self, obs: Observation) -> Decision:
        return Decision(w=0.1, payload=self.SHAPES[obs.tick % len(self.SHAPES)])


# --- the missions ---------------------------------------------------------------------------

_PARAMS = Params(area_w=600.0, area_h=600.0)
_CHATTER = "deploy.conformance:Chatter"


def _mission(name: str, options: Mapping[str, Any] | None, params: Params, **kw: Any) -> MissionSpec:
    base: dict[str, Any] = {"params": params, "uavs": 3, "seed": 7, "duration_s": 30.0, "stop_coverage": None,
                            "policies": (name,), "policy_options": {name: dict(options)} if options else {}}
    base.update(kw)
    return MissionSpec(**base)


@dataclass(slots=True)
class _Flown:
    decisions: list[tuple[Any, ...]]  # (uav, tick, w, heading, target, payload bytes)
    summary: dict[str, Any]
    refused: int  # payloads refused, over the UAVs flying the policy under test
    trajectory: np.ndarray
    times: list[float]
    stopped: str | None = None  # a UAV of the policy under test lost because its policy failed


def _fly(spec: MissionSpec, under_test: str) -> _Flown:
    from sim_world.engine import InprocEngine

    eng = InprocEngine(spec)
    decisions: list[tuple[Any, ...]] = []
    times: list[float] = []
    wrapped: set[int] = set()

    def wrap(uav: int, core: Any) -> None:
        inner = core.policy.decide

        def decide(obs: Observation) -> Any:
            t0 = _clock()
            d = inner(obs)
            times.append(_clock() - t0)
            if isinstance(d, Decision):
                try:
                    payload = msgpack.packb(d.payload, use_bin_type=True)
                except Exception:
                    payload = repr(d.payload).encode()
                decisions.append((uav, obs.tick, d.w, d.heading, d.target, payload))
            return d

        core.policy.decide = decide
        wrapped.add(id(core))

    original = eng._tick

    def tick(k: int) -> str | None:
        for i, core in eng.agents.items():  # cores made by restarts and spawns too
            if id(core) not in wrapped and core.policy_name == under_test:
                wrap(i, core)
        return original(k)

    eng._tick = tick  # type: ignore[method-assign]
    result = eng.run()
    refused = sum(a.stats.payloads_refused for a in result.agents.values() if a.policy_name == under_test)
    stopped = next((f"UAV {x['uav']} at tick {x['tick']}: {x['reason']}" for x in result.summary["unscripted_losses"]
                    if x["reason"].startswith("agent stopped")), None)
    return _Flown(decisions, result.summary, refused, result.trajectory, times, stopped)


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """Python's and numpy's global generators seeded with ``seed``, put back afterwards."""
    state, np_state = random.getstate(), np.random.get_state()
    try:
        random.seed(seed)
        np.random.seed(seed)
        yield
    finally:
        random.setstate(state)
        np.random.set_state(np_state)


@contextlib.contextmanager
def _other_world(seed: int) -> Iterator[None]:
    """Global generators seeded with ``seed``, and the clocks of ``time`` moved by a day and
    running at 0.37 s a call: a policy that reads them decides differently."""
    names = ("time", "time_ns", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns")
    saved = {n: getattr(time, n) for n in names}
    calls = [0]

    def fake(ns: bool) -> Callable[[], float | int]:
        def clock() -> float | int:
            calls[0] += 1
            t = 86_400.0 + 1e6 + 0.37 * calls[0]
            return int(t * 1e9) if ns else t
        return clock

    with _seeded(seed):
        try:
            for n in names:
                setattr(time, n, fake(n.endswith("_ns")))
            yield
        finally:
            for n, f in saved.items():
                setattr(time, n, f)


def _error(exc: BaseException) -> str:
    frame = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" (at {frame.filename.rsplit('/', 1)[-1]}:{frame.lineno})" if frame else ""
    return f"{type(exc).__name__}: {str(exc)[:160]}{where}"


def _first_difference(a: list[tuple[Any, ...]], b: list[tuple[Any, ...]]) -> str:
    for x, y in zip(a, b, strict=False):
        if x != y:
            return f"UAV {x[0]} at tick {x[1]}: {_shown(x)} against {_shown(y)}"
    return f"{len(a)} decisions against {len(b)}"


def _shown(d: tuple[Any, ...]) -> str:
    return f"w={d[2]!r:.20} heading={d[3]!r:.20} target={d[4]!r:.40} payload={d[5]!r:.30}"


def check_policy(policy: str, *, options: Mapping[str, Any] | None = None, params: Params | None = None,
                 budget_ms: float = 10.0) -> Report:
    """Run every check of :data:`CHECKS` on the policy named ``policy`` (a built-in name,
    ``package.module:Class`` or a plug-in's entry-point name) with ``options``; the missions
    use ``params`` (default: the paper's parameters on a 600 m square) with their area and
    swarm of the kit."""
    report = Report(policy, budget_ms=budget_ms)
    add = report.results.append
    p = params if params is not None else _PARAMS
    base = _mission(policy, options, p)
    try:
        check_policies(base)
    except ConfigError as exc:
        add(CheckResult("first decision", False, exc.reason))
        return report
    add(CheckResult("first decision", True))
    flown: list[_Flown] = []

    def fly(spec: MissionSpec) -> _Flown | str:
        try:
            f = _fly(spec, policy)
        except Exception as exc:  # the policy's own error, reported as the property it breaks
            return _error(exc)
        flown.append(f)
        return f.stopped or f  # a policy that raised or broke the contract loses its UAV: the property fails

    def same_decisions(name: str, x: _Flown | str, y: _Flown | str, differ: str) -> None:
        if isinstance(x, str) or isinstance(y, str):
            add(CheckResult(name, False, x if isinstance(x, str) else str(y)))
        else:
            same = x.decisions == y.decisions
            add(CheckResult(name, same, "" if same else f"{differ}: {_first_difference(x.decisions, y.decisions)}"))

    with _seeded(1):
        a = fly(base)
    with _seeded(1):
        b = fly(base)
    same_decisions("deterministic for a seed", a, b, "two runs differ")
    with _other_world(2):
        c = fly(base)
    same_decisions("no wall clock or global random state", a, c, "another global seed and clock change its decisions")

    alone = fly(replace(base, uavs=1, initial=((100.0, 300.0, 0.0),)))
    if isinstance(alone, str):
        add(CheckResult("no neighbours", False, alone))
    else:
        grew = alone.summary["coverage_final"] > 0.4
        add(CheckResult("no neighbours", grew, "" if grew else
                        f"a lone UAV covered only {alone.summary['coverage_final']:.0%} of the area in 30 s"))

    stale = fly(replace(base, uavs=4, policies=(policy, policy, policy, _CHATTER),
                        radio=RadioConfig(latency="constant", latency_ms=1000.0, loss=0.3),
                        events=(Event(5.0, "freeze", 1), Event(15.0, "thaw", 1), Event(20.0, "kill", 2))))
    add(CheckResult("stale and silent neighbours", not isinstance(stale, str),
                    stale if isinstance(stale, str) else ""))

    restart = fly(replace(base, events=(Event(15.0, "restart", 0),)))
    add(CheckResult("restart from an empty map", not isinstance(restart, str),
                    restart if isinstance(restart, str) else ""))

    edge = fly(replace(base, uavs=1, duration_s=90.0, initial=((5.0, 5.0, -3 * math.pi / 4),)))
    if isinstance(edge, str):
        add(CheckResult("a UAV at the area's edge", False, edge))
    else:
        xy = edge.trajectory[:, 0, :2]
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= p.area_w) & (xy[:, 1] >= 0) & (xy[:, 1] <= p.area_h)
        allowed = 2 * math.pi / p.w_max  # twice a full-rate U-turn: turning back, and flying back in
        back = bool(inside[1: round(allowed / p.T) + 1].any())
        out_s = float((~inside).sum()) * p.T
        ok = back and out_s <= allowed
        add(CheckResult("a UAV at the area's edge", ok, "" if ok else
                        (f"not back inside within {allowed:.0f} s" if not back else
                         f"outside the area {out_s:.0f} s of 90 (at most {allowed:.0f} s: twice a full-rate "
                         f"U-turn)")))

    refused = sum(f.refused for f in flown)
    add(CheckResult("payload within the cap", refused == 0, "" if refused == 0 else
                    f"{refused} payloads refused (cap {int(p.payload_cap)} bytes, or not msgpack-able)"))

    times = sorted(t for f in flown for t in f.times)
    if times:
        report.decision_ms_median = statistics.median(times) * 1e3
        report.decision_ms_p99 = times[min(len(times) - 1, int(0.99 * len(times)))] * 1e3
        ok = report.decision_ms_p99 <= budget_ms
        add(CheckResult("decision time", ok, f"median {report.decision_ms_median:.3f} ms, p99 "
                                             f"{report.decision_ms_p99:.3f} ms (budget p99 {budget_ms:g} ms)"))
    else:
        add(CheckResult("decision time", False, "no decision was timed"))
    return report


def assert_conforms(policy: str, **kw: Any) -> Report:
    """For a user's own tests: ``check_policy`` and an ``AssertionError`` listing every
    failed property if any fails."""
    report = check_policy(policy, **kw)
    if not report.ok:
        raise AssertionError(report.format())
    return report
