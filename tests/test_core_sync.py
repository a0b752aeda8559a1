"""The agent core's map synchronisation, driven by hand (no world, no network)."""

import numpy as np

from antiflock_agents.beacon import Beacon
from antiflock_agents.core import AgentCore, Pose
from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params

P = Params()
G = Grid.from_params(P)


def pair():
    return AgentCore(0, P, G, []), AgentCore(1, P, G, [])


def _walk(k, i):
    return Pose(300.0 + 900 * i + 15 * k, 1000.0 + 3 * k, 0.0)


def exchange(a, b, ticks, start=0, drop=lambda k, i: False):
    """Lockstep with one-tick latency; ``drop(k, sender)`` loses a beacon."""
    inbox = {0: [], 1: []}
    for k in range(start, start + ticks):
        _, ba = a.step(k, _walk(k, 0), inbox[0])
        _, bb = b.step(k, _walk(k, 1), inbox[1])
        inbox = {0: [] if drop(k, 1) else [bb], 1: [] if drop(k, 0) else [ba]}
    return inbox


def test_first_beacon_is_a_keyframe_and_then_deltas_are_small():
    a, _ = pair()
    _, b1 = a.step(0, Pose(500, 500, 0))
    _, b2 = a.step(1, Pose(503, 500, 0))
    assert b1.keyframe and not b2.keyframe
    assert len(b2.delta) < len(b1.delta) + 10


def test_a_peer_heard_mid_stream_is_resynced_by_keyframe():
    a, b = pair()
    for k in range(20):  # a runs alone for a while, building a map
        a.step(k, _walk(k, 0))
    inbox = {0: [], 1: []}
    for k in range(20, 26):
        _, ba = a.step(k, _walk(k, 0), inbox[0])
        _, bb = b.step(k, _walk(k, 1), inbox[1])
        inbox = {0: [bb], 1: [ba]}
        if k == 20:
            assert not ba.keyframe
        if k == 21:
            assert 0 in bb.resync  # b heard a mid-stream and asks
        if k == 22:
            assert ba.keyframe
    assert b.peers[0].synced_seq is not None
    assert (b.map.stamps >= np.where(a.map.stamps <= 24, a.map.stamps, 0)).all()


def test_maps_converge_after_loss_stops():
    a, b = pair()
    rng = np.random.default_rng(0)
    lossy = rng.random((200, 2)) < 0.5
    inbox = exchange(a, b, 200, drop=lambda k, i: lossy[k, i])
    assert a.stats.resync_requests + b.stats.resync_requests > 0
    # loss stops; within the documented bound (3 ticks + round trips) both hold each other's past
    for k in range(200, 210):
        _, ba = a.step(k, _walk(k, 0), inbox[0])
        _, bb = b.step(k, _walk(k, 1), inbox[1])
        inbox = {0: [bb], 1: [ba]}
    old_a = np.where(a.map.stamps <= 205, a.map.stamps, 0)
    old_b = np.where(b.map.stamps <= 205, b.map.stamps, 0)
    assert (b.map.stamps >= old_a).all() and (a.map.stamps >= old_b).all()


def test_restarted_peer_gets_the_map_back():
    a, b = pair()
    exchange(a, b, 50)
    b2 = AgentCore(1, P, G, [])  # fresh process, same id, empty map
    inbox = {0: [], 1: []}
    for k in range(50, 56):
        _, ba = a.step(k, _walk(k, 0), inbox[0])
        _, bb = b2.step(k, _walk(k, 1), inbox[1])
        inbox = {0: [bb], 1: [ba]}
    old_a = np.where(a.map.stamps <= 50, a.map.stamps, 0)
    assert (b2.map.stamps >= old_a).all()


def test_malformed_delta_is_counted_and_dropped():
    a, _ = pair()
    bad = Beacon(1, 0, 10.0, 10.0, 0.0, 1, True, (), b"\x01garbage")
    a.step(1, Pose(500, 500, 0), [bad])
    assert a.stats.beacons_rejected == 1 and a.stats.beacons_heard == 0
    assert 1 not in a.peers
    assert any(r.startswith("delta:") for r in a.stats.rejected_reasons)


def test_neighbour_table_holds_then_drops_a_silent_peer():
    a, b = pair()
    _, bb = b.step(0, Pose(600, 500, 0))
    a.step(1, Pose(500, 500, 0), [bb])
    assert [n.uav for n in a.neighbours(1)] == [1]
    hold = round(P.neighbour_hold / P.T)
    assert [n.uav for n in a.neighbours(hold)] == [1]
    assert a.neighbours(hold + 1) == ()
    assert a.neighbours(3)[0].age_ticks == 3
