"""The ``antiflock`` command line: it parses, reads the environment once, dispatches to
:mod:`deploy.commands`, and maps every deliberate error to one line and an exit status."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from antiflock_agents.errors import AntiflockError, ConfigError, ScenarioError
from antiflock_agents.mission import LIMITS
from antiflock_agents.policy import BUILTIN

from .commands import (
    cmd_agent,
    cmd_experiment,
    cmd_host,
    cmd_monitor,
    cmd_nemesis,
    cmd_params,
    cmd_policy_check,
    cmd_policy_list,
    cmd_router,
    cmd_run,
    cmd_scenario_check,
    cmd_scenario_resolve,
    cmd_secure_init,
    cmd_world,
)
from .environment import RUNTIME_ENV, Environment, run_async, zenoh_runtime
from .procs import die_with_parent
from .scenario import MAX_SPEED
from .settings import number_text

__all__ = ["build_parser", "main", "run_async"]


def _kv(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()

def _zenoh_args(p: argparse.ArgumentParser, connect_required: bool = False) -> None:
    p.add_argument("--connect", action="append", metavar="ENDPOINT", required=connect_required,
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh configuration file (json5), applied first")
    p.add_argument("--cfg", action="append", metavar="KEY:VALUE",
                   help="Zenoh configuration override, applied last (repeatable)")
    p.add_argument("--secure", metavar="DIR", help="secure mode: mutual TLS with this process's certificate from "
                                                   "DIR (antiflock secure init), docs/security.md")

class _Parser(argparse.ArgumentParser):
    """Bad command-line input is one line (the option and the problem) and status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

def _number(lo: float, hi: float, *, integer: bool = False, lo_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (or (lo, hi]), an integer if asked."""

    def parse(text: str) -> float:
        try:
            v: float = number_text(text, integer)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{'an integer' if integer else 'a number'} expected, "
                                             f"got {text!r:.40}") from None
        if (not integer and not math.isfinite(v)) or v > hi or (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a number'} in "
                                             f"{'(' if lo_open else '['}{lo:g}, {hi:g}], got {text!r:.40}")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse

def _cluster(text: str) -> str:
    from .cluster import check_address

    try:
        return check_address(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.reason) from None

def _run_id(text: str) -> str:
    from antiflock_agents.keys import valid_run_id

    if not valid_run_id(text):
        raise argparse.ArgumentTypeError(f"must match [A-Za-z0-9_.-]{{1,64}}, got {text!r:.70}")
    return text

def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="antiflock", description="Distributed anti-flocking UAV coverage.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="run a mission (the paper's, or a scenario file) and write a run directory")
    r.add_argument("scenario", nargs="?", help="scenario file (TOML, see docs/scenarios.md); flags override it")
    r.add_argument("--engine", choices=["zenoh", "inproc"], default=None,
                   help="zenoh (default): router, world and one process per UAV; inproc: all in this process")
    r.add_argument("--clock", choices=["lockstep", "realtime"], default=None,
                   help="lockstep (default, deterministic) or realtime (wall clock × --speed)")
    r.add_argument("--speed", type=_number(0, MAX_SPEED, lo_open=True), default=None,
                   help="realtime speed factor (default 1)")
    r.add_argument("--uavs", type=_number(1, LIMITS["uavs"], integer=True), default=None, help="swarm size (default 5)")
    r.add_argument("--seed", type=_number(0, LIMITS["seed"], integer=True), default=None,
                   help="random seed (default 1)")
    r.add_argument("--duration", type=_number(0, LIMITS["duration_s"], lo_open=True), default=None,
                   help="simulated seconds at most (default 1200)")
    r.add_argument("--target", type=_number(0, 1), default=None,
                   help="stop at this cumulative coverage (default 0.99; 0 runs the whole duration)")
    r.add_argument("--policy", default=None, metavar="NAME",
                   help=f"policy of every UAV: {', '.join(BUILTIN)}, package.module:Class, or an installed "
                        f"plug-in's name (docs/api.md)")
    r.add_argument("--obstacles", choices=["none", "paper"], default=None,
                   help="paper: the three obstacles of §4.3")
    r.add_argument("--radio-latency", metavar="L", help="3t (ticks), 200ms, uniform:100-300ms or exp:150ms")
    r.add_argument("--radio-loss", type=_number(0, 1), metavar="P", help="Bernoulli loss per reception, 0..1")
    r.add_argument("--radio-bandwidth", type=_number(1, 1e12), metavar="BPS",
                   help="per-sender cap, bits per second")
    r.add_argument("--deadline", type=_number(0, 3600, lo_open=True), default=None,
                   help="lockstep: seconds the world waits for an agent's answer (default 5)")
    r.add_argument("--set", action="append", type=_kv, metavar="NAME=VALUE",
                   help="override a parameter (see `antiflock params`) or radio.<field>; repeatable")
    r.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="use these running routers instead of embedding one")
    r.add_argument("--zenoh-config", metavar="FILE", help="Zenoh configuration file (json5) for every child")
    r.add_argument("--cfg", action="append", metavar="KEY:VALUE", help="Zenoh configuration override for every "
                                                                       "child, applied last (repeatable)")
    r.add_argument("--secure", metavar="DIR",
                   help="secure mode: every process with its own certificate from DIR (antiflock secure init), "
                        "mutual TLS and the router's access control (docs/security.md)")
    r.add_argument("--fixed-layout", action="store_true",
                   help="BENCHMARKING ONLY: start the children without address-space randomisation "
                        "(docs/deploy.md); never on a network you do not trust")
    r.add_argument("--out", help="run directory (default runs/<timestamp>-…)")
    r.add_argument("--run-id", type=_run_id, help="the run's Zenoh namespace (default: made from the time)")
    r.add_argument("--resume", metavar="RUN-DIR",
                   help="continue this killed lockstep run from its checkpoint, with its own scenario "
                        "(docs/reliability.md)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=cmd_run)

    ro = sub.add_parser("router", help="run an embedded Zenoh router")
    ro.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                    help="endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    _zenoh_args(ro)
    ro.set_defaults(func=cmd_router)

    w = sub.add_parser("world", help="run the world process (physics, radio, recording)")
    w.add_argument("--scenario",
                   help="scenario file (.toml) or resolved scenario JSON (a run directory's scenario.json)")
    w.add_argument("--run-id", type=_run_id, required=True, help="the run's namespace: antiflock/<run-id>/…")
    w.add_argument("--out", help="run directory to write")
    w.add_argument("--resume", metavar="RUN-DIR",
                   help="continue this killed lockstep run from its checkpoint (instead of --scenario and --out); "
                        "start its agents with --resume-at TICK (docs/reliability.md)")
    w.add_argument("--checkpoint-every", type=_number(0, 10**9, integer=True), default=100, metavar="TICKS",
                   help="lockstep: write a checkpoint at most every TICKS ticks (default 100; 0: none)")
    w.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    w.add_argument("--speed", type=_number(0, MAX_SPEED, lo_open=True), default=1.0)
    w.add_argument("--wait-agents", type=_number(0, 86400, lo_open=True), default=60.0,
                   help="seconds to wait for every agent (default 60)")
    w.add_argument("--router-grace", type=_number(0, 86400, lo_open=True), default=60.0,
                   help="how long the run waits for a lost router to come back before it ends (default 60 s)")
    w.add_argument("--lease-ms", type=_number(100, 3_600_000, integer=True), default=3000,
                   help="Zenoh link lease: a router lost without a word is noticed after this (default 3000)")
    w.add_argument("-v", "--verbose", action="store_true")
    _zenoh_args(w, connect_required=False)
    w.set_defaults(func=cmd_world)

    ag = sub.add_parser("agent", help="run one UAV's agent process")
    ag.add_argument("--id", type=_number(0, LIMITS["uavs"], integer=True), required=True, help="UAV id, 0 … N−1")
    ag.add_argument("--scenario", help="resolved scenario JSON (default: ask the run's world over Zenoh)")
    ag.add_argument("--run-id", type=_run_id, required=True)
    ag.add_argument("--lease-ms", type=_number(100, 3_600_000, integer=True), default=3000,
                    help="Zenoh link lease: a frozen agent is declared gone after this (default 3000)")
    ag.add_argument("--world-timeout", type=_number(0, 86400, lo_open=True), default=60.0,
                    help="exit if no world appears (default 60 s)")
    ag.add_argument("--world-grace", type=_number(0, 86400, lo_open=True), default=30.0,
                    help="how long the world's token may be gone (a frozen world) before this agent leaves "
                         "(default 30 s)")
    ag.add_argument("--resume-at", type=_number(0, 10**9, integer=True), metavar="TICK",
                    help="join a resumed run: rebuild this UAV's state at the end of TICK first")
    ag.add_argument("--restarted", action="store_true",
                    help="this process replaces one of this UAV that crashed (its policy is told so at start)")
    ag.add_argument("-v", "--verbose", action="store_true")
    _zenoh_args(ag, connect_required=False)
    ag.set_defaults(func=cmd_agent)

    sc = sub.add_parser("scenario", help="scenario files")
    scs = sc.add_subparsers(dest="scenario_command", required=True)
    chk = scs.add_parser("check", help="validate scenario files without running them; exit 1 if a file has problems")
    chk.add_argument("files", nargs="+")
    chk.set_defaults(func=cmd_scenario_check)
    res = scs.add_parser("resolve", help="write the resolved scenario JSON for world, agents and hosts")
    res.add_argument("file")
    res.add_argument("--out", help="file to write (default: standard output)")
    res.set_defaults(func=cmd_scenario_resolve)

    po = sub.add_parser("policy", help="policies: list them, check one against the agent API (docs/api.md)")
    pos = po.add_subparsers(dest="policy_command", required=True)
    pc = pos.add_parser("check", help="run the conformance kit on a policy; exit 1 if a property fails")
    pc.add_argument("name", help="a built-in name, package.module:Class, or an installed plug-in's name")
    pc.add_argument("--option", action="append", metavar="KEY=VALUE",
                    help="one of the policy's options (repeatable)")
    pc.add_argument("--budget-ms", type=_number(0, 10_000, lo_open=True), default=10.0,
                    help="decision-time budget, 99th percentile (default 10 ms)")
    pc.set_defaults(func=cmd_policy_check)
    pl = pos.add_parser("list", help="the built-in policies and those installed plug-ins provide")
    pl.set_defaults(func=cmd_policy_list)

    ex = sub.add_parser("experiment",
                        help="run a grid of scenarios × values × seeds (or: paper, comms, safety, policies)")
    ex.add_argument("spec", help="experiment file (TOML), or 'paper', 'comms', 'safety' or 'policies' for the "
                                 "built-in studies")
    ex.add_argument("--out", help="output directory (default runs/experiment-<name>); rerun to resume")
    ex.add_argument("--workers", type=_number(1, 256, integer=True),
                    help="runs at a time (default: 2 single-process runs, distributed ones one at a time; "
                         "an experiment file: its workers; with --cluster: as many as the cluster takes)")
    ex.add_argument("--cluster", type=_cluster, metavar="tcp://HOST:PORT",
                    help="run on the workers of this Dask scheduler (needs the extra antiflock[cluster]; "
                         "docs/scenarios.md#experiments)")
    ex.add_argument("--seeds", type=_number(1, LIMITS["seeds"], integer=True),
                    help="paper, safety, policies / comms: seeds per point (default 10 / 20)")
    ex.add_argument("--table1-runs", type=_number(1, 10_000, integer=True), default=50,
                    help="paper: runs per Table 1 column (default 50)")
    ex.add_argument("--no-distributed", action="store_true",
                    help="paper, comms, safety, policies: skip the distributed runs")
    ex.set_defaults(func=cmd_experiment)

    mo = sub.add_parser("monitor", help="live terminal view of a run (or of a finished run directory)")
    mo.add_argument("run", nargs="?", help="run id (default: the first run seen) or a run directory")
    mo.add_argument("--frames", type=_number(1, 10**9, integer=True), help="exit after this many redraws")
    mo.add_argument("--plain", action="store_true", help="print frames one after another (no screen control)")
    mo.add_argument("--wait", type=_number(0, 86400, lo_open=True), default=30.0,
                    help="give up if no run is seen within this (default 30 s)")
    mo.add_argument("--identity", default="monitor-0", help="secure mode: the monitor identity (default monitor-0)")
    mo.add_argument("--web", action="store_true", help="serve a live web view on localhost instead")
    mo.add_argument("--port", type=_number(0, 65535, integer=True), default=8765,
                    help="web view port (default 8765; 0: any free port)")
    _zenoh_args(mo)
    mo.set_defaults(func=cmd_monitor)

    ne = sub.add_parser("nemesis", help="a seeded schedule of faults over a long lockstep run, invariants checked "
                                         "after it (docs/reliability.md)")
    ne.add_argument("--seed", type=_number(0, 2**32 - 1, integer=True), default=1,
                    help="the scenario's seed and the schedule's (default 1)")
    ne.add_argument("--duration", type=_number(0, 10**6, lo_open=True), default=600.0,
                    help="simulated seconds (default 600)")
    ne.add_argument("--uavs", type=_number(2, 64, integer=True), default=5, help="agent processes (default 5)")
    ne.add_argument("--faults", type=_number(1, 10**4, integer=True), default=10,
                    help="faults, one per slot of at least 30 simulated seconds (default 10)")
    ne.add_argument("--out", help="output directory (default runs/nemesis-<seed>-<timestamp>)")
    ne.set_defaults(func=cmd_nemesis)

    h = sub.add_parser("host", help="per-machine supervisor: run this machine's agents, inject their failures")
    h.add_argument("--scenario", help="resolved scenario JSON, the run's scenario.json (default: ask the "
                                      "run's world over Zenoh and keep a copy in the log directory)")
    h.add_argument("--run-id", type=_run_id, required=True)
    h.add_argument("--uavs", default="", help="comma-separated ids of the agents this machine runs")
    h.add_argument("--name", default="local", help="this host's name (default local)")
    h.add_argument("--spawn", action="store_true", help="this host starts UAVs of 'spawn' events")
    h.add_argument("--lease-ms", type=_number(100, 3_600_000, integer=True), default=3000)
    h.add_argument("--world-timeout", type=_number(0, 86400, lo_open=True), default=60.0,
                   help="without --scenario: how long to wait for the world's answer (default 60 s)")
    h.add_argument("--fixed-layout", action="store_true",
                   help="BENCHMARKING ONLY: start the agents without address-space randomisation (docs/deploy.md)")
    h.add_argument("--log-dir", help="agent logs (default host-<name>-logs/)")
    h.add_argument("--exit-with-agents", action="store_true", help="exit once all its agents have exited")
    h.add_argument("--resume-at", type=_number(0, 10**9, integer=True), metavar="TICK",
                   help="a resumed run: its agents' first processes rebuild their state at the end of TICK")
    h.add_argument("-v", "--verbose", action="store_true")
    _zenoh_args(h)
    h.set_defaults(func=cmd_host)

    se = sub.add_parser("secure", help="secure mode: certificates and access control")
    ses = se.add_subparsers(dest="secure_command", required=True, parser_class=_Parser)
    si = ses.add_parser("init", help="create a CA, one certificate per process identity and the router's ACL")
    si.add_argument("dir", help="the secure directory to create (mode 0700)")
    si.add_argument("--uavs", type=_number(1, LIMITS["uavs"], integer=True), default=5,
                    help="agent identities agent-0 … agent-(N−1) (default 5; count spawned UAVs too)")
    si.add_argument("--hosts", default="local",
                    help="comma-separated host names, one supervisor identity host-<name> each "
                         "(default local: the supervisor of antiflock run)")
    si.add_argument("--monitors", type=_number(0, 1000, integer=True), default=1,
                    help="monitor identities monitor-0 … (default 1)")
    si.add_argument("--router-address", action="append", metavar="ADDRESS",
                    help="a name or IP address clients reach the router at (repeatable; default localhost, "
                         "127.0.0.1)")
    si.add_argument("--days", type=_number(1, 3650, integer=True), default=365,
                    help="validity of the certificates, at most the CA's 3650 (default 365)")
    si.add_argument("--force", action="store_true", help="replace an existing CA and all its certificates")
    si.set_defaults(func=cmd_secure_init)

    p = sub.add_parser("params", help="list the parameters and their defaults")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_params)
    return ap

def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


#: commands that open Zenoh sessions, and the runtime their processes get (see main)

SESSION_COMMANDS = {"run", "router", "world", "agent", "host", "monitor", "experiment", "nemesis"}
#: commands whose long waits end on SIGTERM/SIGHUP as on Ctrl-C (the asyncio ones, the
#: router and the host handle signals themselves)

INTERRUPTIBLE = {"run", "monitor", "experiment", "nemesis"}

def main(argv: Sequence[str] | None = None) -> int:
    """Parse, read the environment once, dispatch, and map every deliberate error
    (:class:`AntiflockError`) to one line on stderr and its exit status. Anything else is
    a bug and shows its traceback."""
    args = build_parser().parse_args(argv)
    env = args.env = Environment.read(os.environ)
    # reads and clears ANTIFLOCK_PARENT_PID; an agent may be frozen (SIGSTOP) when its owner dies
    args.owner_pid = die_with_parent(signal.SIGKILL if args.command == "agent" else signal.SIGTERM)
    # process-wide state this command sets, put back on the way out (main() may be called
    # in-process, by tests or by programs embedding antiflock)
    saved_runtime = os.environ.get(RUNTIME_ENV)
    saved_handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP)}
    if args.command in SESSION_COMMANDS:
        # Zenoh reads its runtime from the environment when the first session opens: set
        # the role's default unless the user chose one (docs/deploy.md, Environment)
        os.environ[RUNTIME_ENV] = env.zenoh_runtime or zenoh_runtime(args.command)
    if args.command in INTERRUPTIBLE:
        # SIGTERM (a CI timeout, `kill`, systemd) and SIGHUP (a closed terminal) end a command
        # the way Ctrl-C does, so the launcher stops its children and keeps the recording
        for sig in saved_handlers:
            signal.signal(sig, _interrupt)
    if args.command == "router" and not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    name = f"antiflock {args.command}" + (f" {args.id}" if args.command == "agent" else "")
    _set_title(args)
    try:
        return _dispatch(args, name)
    finally:
        for sig, handler in saved_handlers.items():
            signal.signal(sig, handler)
        if saved_runtime is None:
            os.environ.pop(RUNTIME_ENV, None)
        else:
            os.environ[RUNTIME_ENV] = saved_runtime

def process_title(args: argparse.Namespace) -> str:
    """What ``ps`` shows for this process: its role and identity first — ``antiflock agent 3
    run=<id>``, ``antiflock world run=<id>``, ``antiflock host a run=<id>``, ``antiflock router
    tcp/…`` — then, in brackets, the command line it was started with."""
    who = {"agent": lambda: f"agent {args.id} run={args.run_id}", "world": lambda: f"world run={args.run_id}",
           "host": lambda: f"host {args.name} run={args.run_id}", "router": lambda: "router " + " ".join(args.listen),
           "monitor": lambda: f"monitor {args.run or ''}".rstrip()}.get(args.command, lambda: args.command)()
    return f"antiflock {who} [{' '.join(sys.argv[1:])}]"

def _set_title(args: argparse.Namespace) -> None:
    try:
        import setproctitle
    except ImportError:  # pragma: no cover - a dependency; a missing one only costs the title
        return
    setproctitle.setproctitle(process_title(args))

def _dispatch(args: argparse.Namespace, name: str) -> int:
    try:
        return int(args.func(args))
    except KeyboardInterrupt:  # Ctrl-C or a signal where a command has no handler of its own
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except ScenarioError as exc:
        print(f"{exc}\n{name}: nothing was started", file=sys.stderr)
        return exc.exit_code
    except AntiflockError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
