"""The radio medium, driven by hand."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import RadioConfig
from sim_world.radio import LatencyHistogram, RadioMedium

T = 0.2


def medium(**cfg) -> RadioMedium[str]:
    return RadioMedium(RadioConfig(**cfg), Rc=400.0, T=T, rng=np.random.default_rng(0))


X = np.array([0.0, 100.0, 399.0, 401.0, 50.0])
Y = np.zeros(5)
ALIVE = np.array([True, True, True, True, False])


def test_range_filter_at_send_time_and_one_tick_latency():
    m = medium()
    m.send(3, 0, "hello", 100, X, Y, ALIVE)
    assert m.deliver(3) == {}
    got = m.deliver(4)
    assert sorted(got) == [1, 2]  # 3 is beyond Rc, 4 is dead, 0 is the sender
    assert m.sent == 1 and m.delivered == 2 and m.stats(5, 1.0)["latency_ms_p50"] == pytest.approx(200.0)


@pytest.mark.parametrize(("cfg", "delay", "at", "exact"), [
    ({}, 0.2, 4, True),  # one tick: heard at k + 1, arriving as it starts
    ({"latency_ticks": 3}, 0.6, 6, True),
    ({"latency": "constant", "latency_ms": 450.0}, 0.45, 6, False),  # between ticks: heard at the next
    ({"latency": "constant", "latency_ms": 201.0}, 0.201, 5, False),  # just after a tick started: the next
    ({"latency": "constant", "latency_ms": 0.0}, 0.0, 4, False),  # at once, heard at k + 1
    ({"bandwidth_bps": 8000.0}, 0.3, 5, False),  # 100 bytes at 8 kbit/s leave after 0.1 s
])
def test_a_realtime_radio_says_when_each_reception_arrives_and_at_which_tick_it_is_heard(cfg, delay, at, exact):
    """What a realtime world schedules by: the delay from the sending tick's time, the tick
    it is heard at (lockstep's arrival tick), and whether it arrives as that tick starts."""
    m = medium(**cfg)
    m.realtime = True
    routed = m.send(3, 0, "hello", 100, X, Y, ALIVE)
    assert [j for j, *_ in routed] == [1, 2]
    for _, d, a, e in routed:
        assert d == pytest.approx(delay) and a == at and e is exact
    assert m.deliver(at) == {}  # nothing is queued in realtime
    lock = medium(**cfg)  # the same tick as lockstep's
    lock.send(3, 0, "hello", 100, X, Y, ALIVE)
    assert sorted(lock.deliver(at)) == [1, 2]


@pytest.mark.parametrize(("cfg", "ticks"), [
    ({"latency_ticks": 3}, 3),
    ({"latency": "constant", "latency_ms": 450.0}, 3),  # rounded up to whole ticks
    ({"latency": "constant", "latency_ms": 0.0}, 1),  # never below one tick in lockstep
])
def test_latency_in_ticks(cfg, ticks):
    m = medium(**cfg)
    m.send(10, 0, "x", 10, X, Y, ALIVE)
    arrivals = [k for k in range(10, 20) if m.deliver(k)]
    assert arrivals == [10 + ticks]


def test_random_latencies_stay_in_their_range():
    m = medium(latency="uniform", latency_ms=200.0, latency_ms_max=1000.0)
    for k in range(200):
        m.send(k, 0, "x", 10, X, Y, ALIVE)
    lat = np.array(m.latency.samples())
    assert lat.min() >= 200.0 and lat.max() <= 1200.0 and len(set(lat)) > 2


def test_bernoulli_loss_rate():
    m = medium(loss=0.3)
    for k in range(2000):
        m.send(k, 0, "x", 10, X, Y, ALIVE)
    rate = m.dropped / (m.dropped + m.delivered)
    assert 0.27 < rate < 0.33


def test_distance_dependent_loss_rises_towards_the_edge():
    m = medium(loss_edge=0.8)
    for k in range(2000):
        m.send(k, 0, "x", 10, X, Y, ALIVE)
    near, far = m.links[(0, 1)], m.links[(0, 2)]
    assert near.drops / 2000 < 0.1 and far.drops / 2000 > 0.7


def test_bandwidth_queues_then_drops():
    # 8000 bit/s = 1000 B/s: a 400-byte beacon occupies the sender for 0.4 s (2 ticks)
    m = medium(bandwidth_bps=8000.0, queue_s=1.0)
    for k in range(10):
        m.send(k, 0, "x", 400, X, Y, ALIVE)
    arrivals = [k for k in range(40) for _ in m.deliver(k).get(1, [])]
    assert arrivals[:3] == [3, 5, 7]  # queueing adds delay
    assert m.dropped > 0  # and the queue overflows


def test_partition_blocks_between_groups():
    m = medium()
    m.partition = {0: 1, 1: 1, 2: 2}
    m.send(0, 0, "x", 10, X, Y, ALIVE)
    assert sorted(m.deliver(1)) == [1]


def test_deterministic_for_a_seed():
    def run():
        m = medium(loss=0.5, latency="exponential", latency_ms=300.0)
        for k in range(100):
            m.send(k, 0, "x", 10, X, Y, ALIVE)
        return [sorted(m.deliver(k).items()) for k in range(120)]
    assert run() == run()


@pytest.mark.parametrize(("cfg", "field"), [
    ({"latency": "soon"}, "radio.latency"), ({"latency_ticks": 0}, "radio.latency_ticks"),
    ({"loss": 1.5}, "radio.loss"), ({"bandwidth_bps": -1.0}, "radio.bandwidth_bps"),
])
def test_config_errors_name_the_field(cfg, field):
    with pytest.raises(ConfigError) as ei:
        RadioConfig(**cfg)
    assert ei.value.field == field


def test_killed_uav_flies_on_when_configured():
    from antiflock_agents.mission import Event, MissionSpec
    from sim_world.engine import InprocEngine
    ev = (Event(10.0, "kill", uav=1),)
    fly = InprocEngine(MissionSpec(seed=1, duration_s=20.0, stop_coverage=None, events=ev,
                                   on_failure="fly_on")).run()
    stop = InprocEngine(MissionSpec(seed=1, duration_s=20.0, stop_coverage=None, events=ev)).run()
    def path(r):
        return np.hypot(*np.diff(r.trajectory[60:, 1, :2], axis=0).T).sum()
    assert path(fly) == pytest.approx(40 * 18.0 * 0.2)  # kept flying on its last command
    assert path(stop) == 0  # removed: stopped
    assert np.all(fly.commands[50:, 1] == fly.commands[50, 1])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 5000.0), min_size=1, max_size=300), st.floats(0.0, 100.0))
def test_latency_histogram_percentiles_match_numpy_on_the_rounded_samples(values, q):
    h = LatencyHistogram()
    for v in values:
        h.add(v)
    rounded = np.array([round(v / h.RESOLUTION_MS) * h.RESOLUTION_MS for v in values])
    assert h.n == len(values) and len(h.samples()) == len(values)
    assert h.percentile(q) == pytest.approx(float(np.percentile(rounded, q)), abs=1e-9)
    assert abs(h.percentile(q) - float(np.percentile(values, q))) <= h.RESOLUTION_MS


def test_latency_histogram_stays_small_over_a_long_lockstep_run():
    m = medium(latency="ticks", latency_ticks=2)
    for k in range(5000):
        m.send(k, 0, "x", 10, X, Y, ALIVE)
    assert m.delivered > 5000 and len(m.latency.counts) == 1  # one bucket: every delivery took 2 ticks
    s = m.stats(3, 5000 * 0.2)
    assert s["latency_ms_p50"] == s["latency_ms_p99"] == 400.0
