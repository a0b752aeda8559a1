"""The world's view of each agent process: a sans-I/O state machine with a transition table.

Theory of operation
-------------------
Every UAV id has one :class:`AgentView`. Its ``state`` changes only through
:meth:`Roster.apply`, and only as :data:`TRANSITIONS` says; the world process feeds it what
it observed (a liveliness token appeared or vanished, an answer came in time or did not,
the scenario froze, thawed, killed or replaced the process) and carries out the
:class:`Effect` s it returns (fail or rejoin the UAV, record an event). Nothing here does
I/O, reads a clock or touches the UAV's physics: that is :class:`~sim_world.world.WorldSim`.

A UAV id is *bound* to one process, named by its Zenoh id (``zid``), the first one whose
liveliness token ``alive/agent/<i>/<zid>`` appears while the id is free. Tokens of other
processes for a bound id are duplicates: refused (an event), never merged; commands are
accepted only from the bound process. The binding is kept when the process is lost (the
same process may come back, e.g. after a freeze longer than its lease) and replaced when
another process appears while the bound one's token is gone (a restart, scripted or by
hand).

States::

    absent ──appear──▶ active ◀──answer── unresponsive
                        │  └──miss──▶──────────┘   │
                        ├──freeze──▶ frozen ──thaw──▶ thawed ──answer──▶ active
                        │                                  └──miss──▶ unresponsive
                        ├──vanish──▶ failed ──appear──▶ returning ──answer──▶ active
                        ├──kill──▶ killing ──vanish──▶ failed
                        └──replace──▶ replacing ──appear (new zid)──▶ active

(``unresponsive``, ``thawed`` and ``returning`` share ``active``'s exits to ``failed``,
``frozen``, ``killing`` and ``replacing``; see :data:`TRANSITIONS` for the whole table.)
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RECIPIENTS", "STATES", "TRANSITIONS", "AgentView", "Effect", "Roster"]

ABSENT, ACTIVE, UNRESPONSIVE, FROZEN, THAWED, FAILED, RETURNING, KILLING, REPLACING = (
    "absent", "active", "unresponsive", "frozen", "thawed", "failed", "returning", "killing", "replacing")
STATES = (ABSENT, ACTIVE, UNRESPONSIVE, FROZEN, THAWED, FAILED, RETURNING, KILLING, REPLACING)

#: states whose process is sent ticks
RECIPIENTS = frozenset({ACTIVE, UNRESPONSIVE, THAWED, RETURNING})
#: states whose answer the lockstep world waits for (until the deadline)
WAITED = frozenset({ACTIVE, THAWED})
_FLYING = (ACTIVE, UNRESPONSIVE, THAWED, RETURNING)

# (state, input) → next state. Inputs: appear, vanish (of the bound process), answer, miss
# (a tick sent and not answered in time; for a frozen UAV: a tick it was not sent), and the
# scenario's freeze, thaw, kill and replace (restart or spawn). Pairs not listed are
# ignored: they change nothing and have no effect.
TRANSITIONS: dict[tuple[str, str], str] = {
    (ABSENT, "appear"): ACTIVE,
    (ABSENT, "replace"): REPLACING,  # a spawned UAV's first process
    **{(s, "answer"): ACTIVE for s in (ACTIVE, UNRESPONSIVE, THAWED, RETURNING)},
    **{(s, "miss"): UNRESPONSIVE for s in (ACTIVE, UNRESPONSIVE, THAWED)},
    (FROZEN, "miss"): FROZEN,
    **{(s, "vanish"): FAILED for s in _FLYING},
    **{(s, "freeze"): FROZEN for s in (ACTIVE, UNRESPONSIVE, THAWED)},
    (FROZEN, "thaw"): THAWED,
    (FROZEN, "vanish"): FROZEN,  # lost contact while frozen: still frozen, token gone
    (FROZEN, "appear"): FROZEN,
    # the token of a process frozen past its lease comes back once it is thawed and reconnects
    # (before or after its first answer): the same state, its token present again
    **{(s, "appear"): s for s in (ACTIVE, UNRESPONSIVE, THAWED)},
    (FAILED, "appear"): RETURNING,
    **{(s, "kill"): KILLING for s in (*_FLYING, FROZEN, FAILED)},
    (KILLING, "vanish"): FAILED,
    **{(s, "replace"): REPLACING for s in (*_FLYING, FROZEN, FAILED, KILLING)},
    (REPLACING, "appear"): ACTIVE,
}


@dataclass(frozen=True, slots=True)
class Effect:
    """What the world must do: ``kind`` is ``fail`` (the UAV is lost: ``name`` is the reason,
    ``fields`` go into the event), ``rejoin`` (a failed UAV flies again), ``bound`` (a process
    now flies the UAV; ``fields["fresh"]`` when it replaces another: a restart or a spawn), or
    ``event`` (record event ``name`` with ``fields``)."""

    kind: str
    uav: int
    name: str = ""
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class AgentView:
    """One UAV id as the world sees its process. ``responsive`` is the second dimension of
    the state: whether its last tick was answered in time (a frozen one's count as missed);
    it decides whom a lockstep tick waits for and which events mark the change."""

    uav: int
    state: str = ABSENT
    zid: str | None = None  # the bound process
    token: bool = False  # the bound process's liveliness token is present
    responsive: bool = True
    generation: int = 0  # processes bound so far
    misses: int = 0
    late: int = 0
    last_answer_tick: int = -1
    last_command_tick: int = 0  # the newest tick any command of the bound process answered


class Roster:
    """Every UAV id's :class:`AgentView`; :meth:`apply` is the only way a state changes."""

    def __init__(self, uavs: int) -> None:
        self.views: dict[int, AgentView] = {i: AgentView(i) for i in range(uavs)}
        self.unscripted_misses = 0  # ticks missed by processes that were not frozen on purpose

    def __getitem__(self, uav: int) -> AgentView:
        return self.views[uav]

    def __contains__(self, uav: object) -> bool:
        return uav in self.views

    def states(self) -> dict[int, str]:
        return {i: v.state for i, v in self.views.items()}

    # -- the transition function --------------------------------------------------------

    def apply(self, uav: int, what: str, k: int, **info: Any) -> list[Effect]:
        """Feed one observation of UAV ``uav`` at tick ``k``; returns the effects to carry out.
        ``info["reason"]`` overrides the failure reason of a ``vanish``."""
        v = self.views[uav]
        before = v.state
        after = TRANSITIONS.get((before, what))
        if after is None:
            return []
        v.state = after
        fx: list[Effect] = []
        if what == "miss":
            v.misses += 1
            if before != FROZEN:
                self.unscripted_misses += 1
            if v.responsive:
                v.responsive = False
                fx.append(Effect("event", uav, "deadline_missed"))
        elif what == "answer":
            v.last_answer_tick = k
            if before == RETURNING:
                fx.append(Effect("rejoin", uav))
            if not v.responsive:
                v.responsive = True
                fx.append(Effect("event", uav, "agent_rejoined", {"misses": v.misses}))
        elif what == "vanish":
            v.token = False
            if before == FROZEN:
                fx.append(Effect("event", uav, "lost_contact_while_frozen"))
            else:
                reason = info.get("reason") or ("killed" if before == KILLING else "liveliness lost")
                fx.append(Effect("fail", uav, reason, {"last_answer_tick": v.last_answer_tick,
                                                       "scripted": before == KILLING}))
        elif what == "appear":
            v.token = True
            if before == FAILED:
                fx.append(Effect("event", uav, "agent_returned"))
            elif before in (ABSENT, REPLACING):
                v.generation += 1
                v.responsive = True
                fx.append(Effect("bound", uav, fields={"fresh": before == REPLACING, "zid": v.zid}))
        return fx

    # -- liveliness ------------------------------------------------------------------------

    def token(self, uav: int, zid: str, alive: bool, k: int) -> list[Effect]:
        """A liveliness token of process ``zid`` for UAV ``uav`` appeared or vanished."""
        v = self.views[uav]
        if alive:
            if v.zid == zid:
                return self.apply(uav, "appear", k)
            if v.zid is None or (not v.token and v.state in (ABSENT, REPLACING, FAILED)):
                # free, or its process is gone: bind this one (a replacement started by hand
                # for a lost UAV returns like the old process would)
                if v.zid is not None and v.state == FAILED:
                    v.generation += 1
                v.zid = zid
                return self.apply(uav, "appear", k)
            return [Effect("event", uav, "duplicate_agent_refused", {"zid": zid, "flown_by": v.zid})]
        if v.zid != zid:
            return []  # a refused duplicate (or a stranger) left
        if v.state == REPLACING:  # the old process of a restart: expected
            v.token = False
            return []
        return self.apply(uav, "vanish", k)

    # -- per tick ----------------------------------------------------------------------------

    def recipients(self, ids: Iterable[int]) -> list[int]:
        """Of ``ids``, those whose process is sent the tick."""
        return [i for i in ids if self.views[i].state in RECIPIENTS]

    def waited(self, ids: Iterable[int]) -> set[int]:
        """Of ``ids``, those whose answer a lockstep tick waits for: responsive, or just thawed."""
        return {i for i in ids if (v := self.views[i]).state == THAWED or (v.state in RECIPIENTS and v.responsive)}

    def accepts(self, uav: int, zid: str) -> bool:
        """Whether a command of process ``zid`` for ``uav`` may be taken at all."""
        v = self.views[uav]
        return v.zid == zid and v.state in RECIPIENTS

    def account(self, k: int, recipients: Iterable[int], answered: Iterable[int],
                frozen: Iterable[int]) -> list[Effect]:
        """End of tick ``k``: the frozen UAVs (not sent the tick; it counts as missed), then
        who of those sent the tick answered in time."""
        fx: list[Effect] = []
        got = set(answered)
        for i in sorted(frozen):
            fx += self.apply(i, "miss", k)
        for i in recipients:
            if i in got:
                fx += self.apply(i, "answer", k)
            elif self.views[i].state != RETURNING:
                fx += self.apply(i, "miss", k)
        return fx
