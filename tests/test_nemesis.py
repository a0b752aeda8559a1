"""The nemesis: its schedule is a pure function of its seed that keeps the promises the
run relies on, and a short seeded run of real processes — agent kill and restart, freeze,
radio partition, router restart, world kill and resume — keeps every invariant. The long
run (``-m nemesis``, docs/reliability.md) is outside the default suite's time budget."""

from __future__ import annotations

import json
import subprocess

import pytest
from hypothesis import given
from hypothesis import strategies as st

from antiflock_agents.errors import ConfigError
from deploy.nemesis import KINDS, MIN_SLOT_S, T, make_schedule, scenario_toml
from deploy.procs import python_cmd
from deploy.scenario import load_scenario

from .zharness import leftovers


def test_the_same_seed_gives_the_same_schedule_and_the_first_slots_hold_every_kind():
    a, b = make_schedule(7, 600.0, 5, 10), make_schedule(7, 600.0, 5, 10)
    assert a == b and a != make_schedule(8, 600.0, 5, 10)
    assert sorted(f.kind for f in a[:5]) == sorted(KINDS)


@given(seed=st.integers(0, 2**32 - 1), faults=st.integers(1, 30), uavs=st.integers(2, 12),
       extra=st.floats(0.0, 300.0))
def test_a_schedule_keeps_what_the_run_relies_on(seed, faults, uavs, extra):
    duration = (faults + 1) * MIN_SLOT_S + extra
    slot = duration / (faults + 1)
    for n, f in enumerate(make_schedule(seed, duration, uavs, faults)):
        s0, s1 = n * slot, (n + 1) * slot
        assert s0 <= f.at < s1 and (f.until is None or f.at < f.until < s1)  # one fault per slot, over within it
        if f.kind in ("kill", "freeze"):
            assert f.uav is not None and 0 <= f.uav < uavs
        if f.kind == "partition":
            assert sorted(u for g in f.groups for u in g) == list(range(uavs)) and all(f.groups)
        if f.kind == "world":  # a checkpoint (every 100 ticks) falls inside the slot, before the kill
            first = -(-round(s0 / T) // 100) * 100
            assert first + 1 < f.tick
        if f.kind == "router":
            assert 0.5 <= f.outage_s <= 2.5


def test_a_schedule_that_does_not_fit_is_one_clear_error():
    with pytest.raises(ConfigError, match="--faults: 10 faults need a mission of at least 330 s"):
        make_schedule(1, 300.0, 5, 10)
    with pytest.raises(ConfigError, match="--uavs"):
        make_schedule(1, 600.0, 1, 5)


def test_the_scenario_of_a_schedule_is_a_valid_scenario(tmp_path):
    sched = make_schedule(3, 400.0, 6, 8)
    p = tmp_path / "n.toml"
    p.write_text(scenario_toml(3, 400.0, 6, sched))
    spec = load_scenario(str(p)).spec
    assert spec.uavs == 6 and spec.params.Rc == 3000.0
    kinds = [e.kind for e in spec.events]
    assert kinds.count("kill") == kinds.count("restart") == sum(f.kind == "kill" for f in sched)
    assert kinds.count("partition") == kinds.count("heal") == sum(f.kind == "partition" for f in sched)


def _nemesis(tmp_path, *args: str, timeout: float) -> dict:
    out = tmp_path / "nem"
    try:
        p = subprocess.run(python_cmd("nemesis", *args, "--out", str(out)), capture_output=True, text=True,
                           timeout=timeout)
    finally:
        assert leftovers(str(out)) == []
    report = json.loads((out / "nemesis.json").read_text())
    assert p.returncode == 0 and report["ok"], (p.stderr[-2000:], report["invariants"])
    assert "every invariant holds" in p.stderr
    return report


def test_the_watch_counts_what_is_not_the_worlds_telemetry_and_keeps_the_rest():
    """Anybody on the router can publish on the telemetry keys the nemesis watches: what is
    not JSON, not an object, or lacks a sound tick or event name is counted, not fatal."""
    from antiflock_agents.bus import Received
    from antiflock_agents.keys import RunKeys
    from deploy.nemesis import _Watch

    w = _Watch("tcp/127.0.0.1:1")
    keys = RunKeys("r1")
    w.swarm_key, w.events_key = keys.telemetry_swarm, keys.telemetry_events
    bad = [b"\xff", b"[1, 2]", b"{\"tick\": \"7\"}", b"{\"tick\": true}", b"{\"tick\": -1}",
           b"{\"tick\": 1" + b"0" * 400 + b"}", b"[" * 100_000, b"{\"tick\": NaN}"]
    for payload in bad:
        w._take(Received(w.swarm_key, payload))
    w._take(Received(w.events_key, b"{\"event\": 3}"))
    assert (w.rejected, w.tick, w.events) == (len(bad) + 1, -1, [])
    w._take(Received(w.swarm_key, json.dumps({"tick": 12}).encode()))
    w._take(Received(w.swarm_key, json.dumps({"tick": 5}).encode()))  # late: the tick never goes back
    w._take(Received(w.events_key, json.dumps({"event": "healed", "tick": 12}).encode()))
    assert (w.rejected, w.tick, w.events) == (len(bad) + 1, 12, [{"event": "healed", "tick": 12}])


@pytest.mark.long
@pytest.mark.integration
def test_a_short_nemesis_run_keeps_every_invariant(tmp_path):
    r = _nemesis(tmp_path, "--seed", "2", "--duration", "180", "--faults", "5", timeout=300)
    assert r["faults_injected"] == dict.fromkeys(KINDS, 1) and r["ticks_recorded"] == 901
    assert [d["kind"] for d in r["infrastructure_faults_done"]] == [f["kind"] for f in r["schedule"]
                                                                     if f["kind"] in ("router", "world")]


@pytest.mark.nemesis
def test_a_long_nemesis_run_keeps_every_invariant(tmp_path):
    r = _nemesis(tmp_path, "--seed", "11", "--duration", "900", "--faults", "20", timeout=1800)
    assert sum(r["faults_injected"].values()) == 20 and r["ticks_recorded"] == 4501
