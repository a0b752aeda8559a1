"""Meshed routers: three sites, each a network namespace with its own Zenoh router and its
own agents, the routers connected to each other; a cut between two routers is a partition of
the swarm.

Layout (a star, as sites often are: a cut of a link in a triangle would be routed around)::

    site b (router B, agents 2, 3) ──── site a (router A, world, agents 0, 1) ──── site c (router C, agent 4)

Each site's processes reach only their own router, on the site's loopback; router B and C
connect to router A over a veth pair. The test cuts the a–b link (``ip link set down`` on
both ends: packets vanish, as on a cut cable; no netem is needed for that, and this kernel
has none) and heals it. The world sees agents 2 and 3 stop answering, then their tokens
vanish when router A's lease on router B expires (the partition, recorded as their loss); the
agents wait for the world within their grace; when the link is back, routers reconnect by
themselves, the agents' tokens reappear and the UAVs rejoin, keeping their maps, and the
maps of the two sides reconverge within the documented bound (docs/reliability.md).
Needs root and ``ip netns``.
"""

from __future__ import annotations

import json
import secrets
import subprocess
import sys

import pytest

from deploy.procs import ProcessGroup, python_cmd

from .test_netns import _add_netns, _netns_available, _sh, _veth
from .zharness import leftovers

pytestmark = pytest.mark.integration

LEASE_MS = 2000  # the routers' link lease: a cut is noticed after this
RECONVERGE_BOUND = 4  # ticks: D + 3 with every UAV in radio range of every other (D = 1 hop)


@pytest.fixture
def sites():
    why = _netns_available()
    if why:
        pytest.skip(why)
    tag = secrets.token_hex(2)
    ns = {s: f"af{tag}m{s}" for s in "abc"}
    made: list[str] = []
    links: dict[str, tuple[str, str]] = {}
    try:
        for name in ns.values():
            _add_netns(name, made)
        for idx, far in enumerate("bc", start=1):
            hub_end, far_end = f"m{far}a{tag}", f"m{far}{far}{tag}"
            _veth(ns["a"], hub_end, f"10.214.{idx}.1", ns[far], far_end, f"10.214.{idx}.2")
            links[far] = (hub_end, far_end)
        yield ns, links
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)


def _link(ns: dict[str, str], links: dict[str, tuple[str, str]], far: str, state: str) -> None:
    hub_end, far_end = links[far]
    _sh("ip", "-n", ns["a"], "link", "set", hub_end, state)
    _sh("ip", "-n", ns[far], "link", "set", far_end, state)


@pytest.mark.long
def test_a_cut_between_meshed_routers_partitions_the_swarm_and_it_heals(tmp_path, sites):
    ns, links = sites
    scen = tmp_path / "s.toml"
    # every UAV in radio range of every other (so D = 1 hop), answers awaited 1 s
    scen.write_text('seed = 21\n[run]\ndeadline = 1.0\n[mission]\nduration = 600.0\nstop_coverage = false\n'
                    '[radio]\nrange = 3000.0\n')
    resolved = tmp_path / "scenario.json"
    subprocess.run(python_cmd("scenario", "resolve", str(scen), "--out", str(resolved)), check=True, timeout=60)
    out = tmp_path / "run"
    run_id = "mesh-" + secrets.token_hex(3)
    pg = ProcessGroup(tmp_path / "logs")
    lease = ["--cfg", f"transport/link/tx/lease:{LEASE_MS}"]
    local = "tcp/127.0.0.1:7447"

    def in_ns(site: str, *args: str) -> list[str]:
        return ["ip", "netns", "exec", ns[site], sys.executable, "-m", "deploy.cli", *args]

    try:
        for site, up in (("a", []), ("b", ["--connect", "tcp/10.214.1.1:7447"]),
                         ("c", ["--connect", "tcp/10.214.2.1:7447"])):
            r = pg.start(f"router-{site}", in_ns(site, "router", "--listen", "tcp/0.0.0.0:7447", *up, *lease),
                         pipe_stdout=True)
            r.wait_line(lambda s: s.startswith("READY"), timeout=30)
        watch = pg.start("watch", ["ip", "netns", "exec", ns["a"], sys.executable, "-m", "tests.ns_watch", local,
                                   run_id], pipe_stdout=True)
        watch.wait_line(lambda s: s == "READY", timeout=30)
        world = pg.start("world", in_ns("a", "world", "--scenario", str(resolved), "--run-id", run_id,
                                        "--out", str(out), "--connect", local))
        for site, uavs in (("a", "0,1"), ("b", "2,3"), ("c", "4")):
            pg.start(f"host-{site}", in_ns(site, "host", "--scenario", str(resolved), "--run-id", run_id,
                                           "--uavs", uavs, "--name", site, "--connect", local,
                                           "--log-dir", str(tmp_path / f"logs-{site}")))

        def tick_at_least(k: int):
            return lambda s: s.startswith("TICK ") and int(s.split()[1]) >= k

        lost: set[int] = set()

        def both_lost(line: str) -> bool:  # in whichever order the world reports them
            if line.startswith("EVENT ") and (e := json.loads(line[6:])).get("event") == "uav_failed":
                lost.add(e.get("uav"))
            return {2, 3} <= lost

        watch.wait_line(tick_at_least(150), timeout=120)
        _link(ns, links, "b", "down")
        try:
            # the partition, as the world sees it: both lost, once the lease ran out
            watch.wait_line(both_lost, timeout=30)
        finally:
            _link(ns, links, "b", "up")
        assert world.popen.wait(timeout=240) == 3, world.tail()  # not complete: losses nobody scripted
    finally:
        pg.stop_all(grace=3)
    assert leftovers(str(tmp_path)) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["finished"] and s["ticks"] == 3001 and s["end_reason"] == "duration"
    assert sorted(x["uav"] for x in s["unscripted_losses"]) == [2, 3], s["unscripted_losses"]
    assert s["uavs_failed"] == 0  # both came back
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    kinds = {(e["event"], e.get("uav")) for e in events}
    assert {("uav_failed", 2), ("uav_failed", 3), ("uav_rejoined", 2), ("uav_rejoined", 3)} <= kinds
    assert not {("uav_failed", u) for u in (0, 1, 4)} & kinds  # the other sites never lost anybody
    missed = {e["uav"] for e in events if e["event"] == "deadline_missed"}
    assert missed == {2, 3}  # seen as unresponsive before they were seen as gone
    reconverged = {e["uav"]: e["ticks"] for e in events if e["event"] == "map_reconverged"}
    assert set(reconverged) == {2, 3} and max(reconverged.values()) <= RECONVERGE_BOUND, reconverged
    assert s["rejoin_convergence_ticks"] and max(s["rejoin_convergence_ticks"]) <= RECONVERGE_BOUND
    for site in "abc":  # no agent left with a failure status
        assert "Traceback" not in (tmp_path / "logs" / f"host-{site}.log").read_text()
