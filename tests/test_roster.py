"""The world's view of each agent process (sim_world/roster.py): the transition table, the
effects of each observation, and that no sequence of observations breaks it."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from sim_world.roster import RECIPIENTS, STATES, TRANSITIONS, Effect, Roster

A, B = "aaaa", "bbbb"


def _kinds(fx: list[Effect]) -> list[tuple[str, str]]:
    return [(e.kind, e.name) for e in fx]


def test_the_table_only_names_known_states_and_inputs():
    inputs = {"appear", "vanish", "answer", "miss", "freeze", "thaw", "kill", "replace"}
    for (state, what), after in TRANSITIONS.items():
        assert state in STATES and after in STATES and what in inputs
    # every state but absent can be left for failed or killing: no state traps a UAV
    assert {s for s, w in TRANSITIONS if w in ("kill", "replace")} >= set(STATES) - {"absent", "replacing"}


def test_inputs_outside_the_table_change_nothing():
    r = Roster(1)
    for what in ("answer", "miss", "vanish", "freeze", "thaw", "kill"):
        assert r.apply(0, what, 0) == [] and r[0].state == "absent"


def test_a_process_binds_misses_rejoins_and_is_lost():
    r = Roster(2)
    fx = r.token(0, A, True, 0)
    assert r[0].state == "active" and r[0].zid == A and _kinds(fx) == [("bound", "")]
    assert r.recipients([0, 1]) == [0] and r.waited([0, 1]) == {0}
    assert _kinds(r.account(3, [0], [], [])) == [("event", "deadline_missed")]
    assert r[0].state == "unresponsive" and r.waited([0]) == set() and r.unscripted_misses == 1
    assert r.account(4, [0], [], []) == []  # still missing: no second event
    fx = r.account(5, [0], [0], [])
    assert _kinds(fx) == [("event", "agent_rejoined")] and fx[0].fields == {"misses": 2}
    assert r[0].state == "active" and r[0].last_answer_tick == 5
    fx = r.token(0, A, False, 9)
    assert _kinds(fx) == [("fail", "liveliness lost")] and fx[0].fields["scripted"] is False
    assert r[0].state == "failed" and r.recipients([0]) == []


def test_duplicates_are_refused_and_commands_come_only_from_the_bound_process():
    r = Roster(1)
    r.token(0, A, True, 0)
    fx = r.token(0, B, True, 1)
    assert _kinds(fx) == [("event", "duplicate_agent_refused")] and fx[0].fields == {"zid": B, "flown_by": A}
    assert r[0].zid == A and r.accepts(0, A) and not r.accepts(0, B)
    assert r.token(0, B, False, 2) == [] and r[0].state == "active"  # the refused one left: nothing happens


def test_a_lost_process_returns_and_flies_at_its_next_answer():
    r = Roster(1)
    r.token(0, A, True, 0)
    r.token(0, A, False, 5)
    assert _kinds(r.token(0, A, True, 9)) == [("event", "agent_returned")] and r[0].state == "returning"
    assert r.waited([0]) == {0}  # it was responsive when lost
    assert _kinds(r.account(10, [0], [0], [])) == [("rejoin", "")] and r[0].state == "active"


def test_a_replacement_started_by_hand_takes_over_a_lost_uav():
    r = Roster(1)
    r.token(0, A, True, 0)
    r.token(0, A, False, 5)
    r.token(0, B, True, 6)
    assert r[0].zid == B and r[0].state == "returning" and r[0].generation == 2
    assert r.token(0, A, True, 7)[0].name == "duplicate_agent_refused"  # the old one, back too late


def test_a_scripted_kill_is_a_scripted_loss():
    r = Roster(1)
    r.token(0, A, True, 0)
    assert r.apply(0, "kill", 10) == [] and r[0].state == "killing" and r.recipients([0]) == []
    fx = r.token(0, A, False, 10)
    assert _kinds(fx) == [("fail", "killed")] and fx[0].fields["scripted"] is True


def test_freeze_and_thaw_count_misses_without_an_incident():
    r = Roster(1)
    r.token(0, A, True, 0)
    r.apply(0, "freeze", 10)
    assert r.recipients([0]) == [] and r[0].state == "frozen"
    assert _kinds(r.account(10, [], [], [0])) == [("event", "deadline_missed")]
    assert r.account(11, [], [], [0]) == [] and r[0].misses == 2
    assert _kinds(r.token(0, A, False, 12)) == [("event", "lost_contact_while_frozen")] and r[0].state == "frozen"
    r.token(0, A, True, 13)
    r.apply(0, "thaw", 14)
    assert r[0].state == "thawed" and r.waited([0]) == {0}  # waited for although unresponsive
    fx = r.account(14, [0], [0], [])
    assert _kinds(fx) == [("event", "agent_rejoined")] and r[0].state == "active"
    assert r.unscripted_misses == 0


def test_a_restart_binds_the_new_process_and_ignores_the_old_ones_exit():
    r = Roster(1)
    r.token(0, A, True, 0)
    gen = r[0].generation
    r.apply(0, "replace", 20)
    assert r.token(0, A, False, 20) == [] and r[0].state == "replacing"
    fx = r.token(0, B, True, 21)
    assert _kinds(fx) == [("bound", "")] and fx[0].fields["fresh"] is True
    assert r[0].state == "active" and r[0].zid == B and r[0].generation == gen + 1


def test_a_spawned_uav_waits_for_its_first_process():
    r = Roster(2)
    r.apply(1, "replace", 30)
    assert r[1].state == "replacing" and r.recipients([1]) == []
    assert r.token(1, B, True, 30)[0].fields["fresh"] is True and r[1].state == "active"


# appear and vanish reach the roster only as tokens (Roster.token binds the process first)
OBS = st.tuples(st.integers(0, 2), st.sampled_from(["answer", "miss", "freeze", "thaw", "kill", "replace", "token"]),
                st.sampled_from([A, B, "cccc"]), st.booleans())


@settings(max_examples=300)
@given(st.lists(OBS, max_size=60))
def test_no_sequence_of_observations_breaks_the_roster(seq):
    r = Roster(3)
    for k, (uav, what, zid, alive) in enumerate(seq):
        fx = r.token(uav, zid, alive, k) if what == "token" else (
            r.account(k, r.recipients([uav]), [uav] if alive else [], []) if what in ("answer", "miss")
            else r.apply(uav, what, k))
        for e in fx:
            assert e.kind in ("fail", "rejoin", "bound", "event") and e.uav == uav
        for i, v in r.views.items():
            assert v.state in STATES
            assert v.state == "absent" or v.zid is not None or v.state == "replacing"
            for z in (A, B, "cccc"):
                assert not r.accepts(i, z) or (z == v.zid and v.state in RECIPIENTS)


def test_a_process_frozen_past_its_lease_has_its_token_again_once_it_reconnects():
    """Frozen past its lease, its token goes; thawed, the process reconnects and its token
    comes back, before or after its first answer. The roster took no 'appear' in those
    states: the world waited 15 s for a token it had been sent, and a later scripted kill
    took a live process for one whose token was gone."""
    for answer_first in (False, True):
        r = Roster(1)
        r.token(0, A, True, 0)
        r.apply(0, "freeze", 1)
        assert _kinds(r.token(0, A, False, 2)) == [("event", "lost_contact_while_frozen")]
        assert r[0].state == "frozen" and not r[0].token
        r.apply(0, "thaw", 3)
        if answer_first:
            r.account(4, [0], [0], [])
            assert r[0].state == "active"
        state = r[0].state
        assert r.token(0, A, True, 5) == [] and r[0].token and r[0].state == state
        r.apply(0, "kill", 6)
        fx = r.token(0, A, False, 7)  # the kill's token loss, as for any live process
        assert _kinds(fx) == [("fail", "killed")] and r[0].state == "failed"
