"""Multi-host on one machine: Linux network namespaces joined by veth pairs.

The router lives in one namespace, the world in another, the agents in two more ("hosts"
a and b), each host with its own `antiflock host` supervisor. `tc netem` adds 20 ms of
delay each way (and 0.5 % loss) on host b's link; on a kernel without the netem qdisc (as
on this project's CI machines) a delaying TCP relay inside host b's namespace adds the same
20 ms each way instead. The run completes; a kill event reaches an agent of host
b through its supervisor; and b's agents answer the world's ticks measurably later.
Only addresses inside these namespaces are used. Needs root and `ip netns`.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.procs import ProcessGroup, python_cmd

from .zharness import leftovers

pytestmark = pytest.mark.integration


def _sh(*args: str) -> None:
    subprocess.run(list(args), check=True, capture_output=True, timeout=30)


def _netns_available() -> str | None:
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if not shutil.which("ip") or not shutil.which("tc"):
        return "iproute2 (ip, tc) is not installed"
    probe = f"afprobe{secrets.token_hex(2)}"
    try:
        _sh("ip", "netns", "add", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"ip netns add failed: {exc}"
    _sh("ip", "netns", "del", probe)
    return None


def _add_netns(name: str, made: list[str]) -> None:
    """A network namespace with its loopback up (``made``: to delete in ``finally``)."""
    _sh("ip", "netns", "add", name)
    made.append(name)
    _sh("ip", "-n", name, "link", "set", "lo", "up")


def _veth(ns_a: str, end_a: str, addr_a: str, ns_b: str, end_b: str, addr_b: str) -> None:
    """A veth pair between two namespaces, each end addressed (``addr``/24) and up."""
    _sh("ip", "link", "add", end_a, "type", "veth", "peer", "name", end_b)
    for ns, end, addr in ((ns_a, end_a, addr_a), (ns_b, end_b, addr_b)):
        _sh("ip", "link", "set", end, "netns", ns)
        _sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", end)
        _sh("ip", "-n", ns, "link", "set", end, "up")


@pytest.fixture
def netns():
    why = _netns_available()
    if why:
        pytest.skip(why)
    tag = secrets.token_hex(2)
    names = {role: f"af{tag}{role}" for role in ("r", "w", "a", "b")}
    made: list[str] = []
    try:
        for ns in names.values():
            _add_netns(ns, made)
        for idx, role in enumerate(("w", "a", "b"), start=1):
            hv = f"h{role}{tag}"
            _veth(names["r"], f"r{role}{tag}", f"10.213.{idx}.1", names[role], hv, f"10.213.{idx}.2")
            if role == "b":  # a slow link to host b: 20 ms each way
                try:
                    _sh("ip", "netns", "exec", names["b"], "tc", "qdisc", "add", "dev", hv, "root", "netem",
                        "delay", "20ms", "loss", "0.5%")
                    names["netem"] = "yes"
                except subprocess.CalledProcessError:
                    # this kernel has no netem qdisc: delay host b's link with a TCP relay in its
                    # namespace instead (tests/delay_relay.py), the same 20 ms each way
                    names["netem"] = ""
        yield names
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


@pytest.mark.parametrize("secure", [pytest.param(False, marks=pytest.mark.long), True], ids=["plain", "secure"])
def test_router_world_and_two_hosts_in_separate_namespaces(tmp_path, netns, secure):
    """``secure``: every process with its own certificate (antiflock secure init), mutual TLS
    across the namespaces, the router enforcing the access control; host b reaches it through
    the delaying relay, TLS end to end."""
    scen = tmp_path / "s.toml"
    scen.write_text('seed = 5\n[mission]\nduration = 16.0\nstop_coverage = false\n'
                    '[[events]]\nat = 8.0\nkind = "kill"\nuav = 4\n')
    resolved = tmp_path / "scenario.json"
    subprocess.run(python_cmd("scenario", "resolve", str(scen), "--out", str(resolved)), check=True, timeout=60)
    out = tmp_path / "run"
    run_id = "netns-" + secrets.token_hex(3)
    pg = ProcessGroup(tmp_path / "logs")

    sec: list[str] = []
    if secure:
        pki = tmp_path / "pki"
        routers = ("127.0.0.1", "10.213.1.1", "10.213.2.1", "10.213.3.1")  # where each namespace reaches it
        addresses = [x for a in routers for x in ("--router-address", a)]
        subprocess.run(python_cmd("secure", "init", str(pki), "--uavs", "5", "--hosts", "a,b", *addresses), check=True,
                       timeout=60, capture_output=True)
        sec = ["--secure", str(pki)]

    def in_ns(role: str, *args: str) -> list[str]:
        return ["ip", "netns", "exec", netns[role], sys.executable, "-m", "deploy.cli", *args, *sec]

    try:
        router = pg.start("router", in_ns("r", "router", "--listen", "tcp/0.0.0.0:7447"), pipe_stdout=True)
        router.wait_line(lambda s: s.startswith("READY"), timeout=30)
        world = pg.start("world", in_ns("w", "world", "--scenario", str(resolved), "--run-id", run_id,
                                        "--out", str(out), "--connect", "tcp/10.213.1.1:7447"))
        b_router = "tcp/10.213.3.1:7447"
        if not netns["netem"]:
            relay = pg.start("relay", ["ip", "netns", "exec", netns["b"], sys.executable,
                                       str(Path(__file__).with_name("delay_relay.py")),
                                       "127.0.0.1", "7447", "10.213.3.1", "7447", "20"], pipe_stdout=True)
            relay.wait_line(lambda s: s == "READY", timeout=30)
            b_router = "tcp/127.0.0.1:7447"
        # host a reads the file; host b has none and asks the world for it over its slow link
        for role, ep, uavs, given in (("a", "tcp/10.213.2.1:7447", "0,1,2", ["--scenario", str(resolved)]),
                                      ("b", b_router, "3,4", [])):
            pg.start(f"host-{role}", in_ns(role, "host", *given, "--run-id", run_id,
                                           "--uavs", uavs, "--name", role, "--connect", ep,
                                           "--log-dir", str(tmp_path / f"logs-{role}")))
        assert world.popen.wait(timeout=240) == 0, world.tail()
    finally:
        pg.stop_all(grace=3)
    assert leftovers(str(tmp_path)) == []
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["ticks"] == 81 and s["uavs_failed"] == 1
    assert "kill agent 4: done" in (tmp_path / "logs" / "host-b.log").read_text()
    fetched = json.loads((tmp_path / "logs-b" / "scenario.json").read_text())
    assert fetched["run_id"] == run_id and fetched["seed"] == 5 and fetched["uavs"] == 5
    p50 = {int(k): v for k, v in s["answer_ms_p50"].items()}
    a, b = [p50[i] for i in (0, 1, 2)], [p50[i] for i in (3, 4)]
    # Host b's agents sit behind 20 ms each way (netem, or the relay that holds every byte
    # 20 ms before passing it on): each of their answers comes ≥ 40 ms after its tick, so
    # their medians do too. Load only adds to it (the one stall that could shorten a
    # measurement is the world's own between sending a tick and reading its clock, a few
    # microseconds of code; it moves a median only if it strikes most of the ticks).
    assert min(b) >= 40.0, p50
    # That the 40 ms are the link's and not the machine's: host a's agents, in the same run,
    # answer faster than b's. No comparison of the kind can be immune to load — it bounds
    # a's answers from above — so this is the weakest one that still tells link from load:
    # relative, not against a fixed figure (a busy machine slows a's and b's agents alike,
    # and that common part cancels out; it fails only if load kept a's agents ≥ 40 ms longer
    # than b's at the median), and on medians of 40 to 80 answers each (one stall moves a
    # maximum, not a median). The minimum over ticks would be more robust still, but the
    # world reports medians only (``answer_ms_p50``).
    assert max(a) < min(b), p50
