"""The ``antiflock`` command line."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as _dt
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from antiflock_agents.errors import AntiflockError, ConfigError, ScenarioError
from antiflock_agents.mission import LIMITS, PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from antiflock_agents.policy import POLICIES
from sim_world.metrics import TickMetrics
from sim_world.recording import write_json_atomic

from .environment import RUNTIME_ENV, Environment, zenoh_runtime
from .procs import die_with_parent
from .scenario import MAX_SPEED, Scenario, load_scenario, parse_latency

__all__ = ["main", "run_async"]

ENV = Environment()


def _kv(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()


class Progress:
    """One self-overwriting line on a terminal; a line every 10% otherwise."""

    def __init__(self, stream=sys.stderr, target: float = 0.99) -> None:  # type: ignore[no-untyped-def]
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0
        self.next_mark = 0.1
        self.target = target

    def __call__(self, m: TickMetrics) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self.last >= 0.2:
                self.last = now
                self.stream.write(f"\r  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%  inst={100 * m.instantaneous:5.1f}%"
                                  f"  alive={m.alive}  ")
                self.stream.flush()
        elif m.coverage >= self.next_mark:
            self.stream.write(f"  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%\n")
            self.next_mark = min(self.next_mark + 0.1, self.target)
            if m.coverage >= self.target:
                self.next_mark = 2.0

    def simple(self, t: float, coverage: float) -> None:
        self.stream.write(f"\r  t={t:7.1f} s  AC={100 * coverage:6.2f}%  " if self.tty else "")
        if not self.tty and coverage >= self.next_mark:
            self.stream.write(f"  t={t:7.1f} s  AC={100 * coverage:6.2f}%\n")
            self.next_mark = min(self.next_mark + 0.1, self.target) if coverage < self.target else 2.0
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")


def _scenario_from_args(a: argparse.Namespace) -> Scenario:
    """The scenario file (or the paper's defaults), then the command line's overrides."""
    sc = load_scenario(a.scenario) if a.scenario else Scenario(MissionSpec())
    spec = sc.spec
    sets = dict(a.set or [])
    radio_sets = {k.split(".", 1)[1]: v for k, v in sets.items() if k.startswith("radio.")}
    params = spec.params.with_overrides({k: v for k, v in sets.items() if not k.startswith("radio.")})
    radio = spec.radio
    if a.radio_latency:
        radio = replace(radio, **parse_latency(a.radio_latency))
    if a.radio_loss is not None:
        radio = replace(radio, loss=a.radio_loss)
    if a.radio_bandwidth is not None:
        radio = replace(radio, bandwidth_bps=a.radio_bandwidth)
    radio = radio.with_overrides(radio_sets)
    changes: dict[str, Any] = {"params": params, "radio": radio}
    if a.uavs is not None:
        changes["uavs"] = a.uavs
        if spec.initial is not None and len(spec.initial) != a.uavs:
            changes["initial"] = None
        if len(spec.policies) > 1:
            changes["policies"] = (spec.policies[0],)
    for flag, key in (("seed", "seed"), ("duration", "duration_s"), ("deadline", "deadline_s")):
        if getattr(a, flag) is not None:
            changes[key] = getattr(a, flag)
    if a.target is not None:
        changes["stop_coverage"] = None if a.target <= 0 else a.target
    if a.policy is not None:
        changes["policies"] = (a.policy,)
    if a.obstacles is not None:
        changes["obstacles"] = PAPER_OBSTACLES if a.obstacles == "paper" else ()
        if not a.scenario:
            changes["name"] = "paper-obstacles" if a.obstacles == "paper" else "paper"
    spec = replace(spec, **changes)
    return replace(sc, spec=spec, engine=a.engine or sc.engine, clock=a.clock or sc.clock,
                   speed=a.speed if a.speed is not None else sc.speed)


def cmd_run(a: argparse.Namespace) -> int:
    from sim_world.engine import InprocEngine

    from .launcher import run_distributed
    from .plots import plot_run
    from .scenario import preflight

    sc = _scenario_from_args(a)
    if sc.engine == "inproc" and (sc.clock != "lockstep" or a.connect or a.secure):
        raise ConfigError("engine", "--clock realtime, --connect and --secure need --engine zenoh")
    spec = sc.spec
    preflight(spec)
    if sc.engine == "zenoh":
        _zenoh_conf(a, "client")  # the Zenoh options the children get: checked here, before they start
        sd = _secure(a)
        if sd is not None:  # every identity the run needs, checked before anything starts
            for who in ("router", "world", "host-local", *(f"agent-{i}" for i in range(spec.max_uavs))):
                sd.check_identity(who)
        from .launcher import MAX_PROCESSES

        _check_speed(sc.speed)
        if spec.max_uavs > MAX_PROCESSES:
            raise ConfigError("--uavs", f"{spec.max_uavs} agent processes exceed the limit of {MAX_PROCESSES} on "
                                        f"one machine (use --engine inproc, or hosts on several machines)")
    out = _writable_dir(a.out if a.out else Path("runs") / (
        _dt.datetime.now().strftime("%Y%m%d-%H%M%S") + f"-{spec.name}-n{spec.uavs}-s{spec.seed}-{sc.engine}"),
        "--out")
    print(f"antiflock: {spec.name}: {spec.uavs} UAVs, seed {spec.seed}, engine {sc.engine}"
          f"{f' ({sc.clock})' if sc.engine == 'zenoh' else ''}, writing {out}/", file=sys.stderr)
    prog = Progress(target=spec.stop_coverage or 1.0)
    try:
        if sc.engine == "inproc":
            s = InprocEngine(spec, out=out, progress=None if a.quiet else prog).run().summary
        else:
            s = run_distributed(spec, out, clock=sc.clock, speed=sc.speed, connect=a.connect or (),
                                progress=None if a.quiet else prog.simple, fixed_layout=a.fixed_layout,
                                zenoh_args=_zenoh_passthrough(a), child_env=ENV.for_children(),
                                secure=_secure(a))
    except KeyboardInterrupt:
        prog.done()
        print(f"antiflock: interrupted; everything up to the last complete tick is in {out}/", file=sys.stderr)
        return 130
    prog.done()
    if not a.no_plots:
        plot_run(out)
    t99 = f"{s['t99_s']:.1f} s" if s["t99_s"] is not None else "not reached"
    print(f"antiflock: coverage {100 * s['coverage_final']:.2f}% after {s['sim_time_s']:.1f} s simulated "
          f"({s['wall_s']:.1f} s wall); t99 {t99}; out of area {s['out_of_area_s']:.1f} s; "
          f"obstacle intrusions {s['obstacle_intrusions']}; separation violations {s['separation_violations']}"
          + (f" (closest pair {s['min_separation_m']:.1f} m)" if s.get("min_separation_m") is not None else ""),
          file=sys.stderr)
    print(str(out))
    if not s.get("complete"):
        why = "; ".join(s.get("incomplete_because") or [f"ended by {s.get('end_reason')}"])
        print(f"antiflock: the run is not complete: {why} (summary.json: incomplete_because)", file=sys.stderr)
        return 3
    return 0


def _zenoh_passthrough(a: argparse.Namespace) -> list[str]:
    """The ``--zenoh-config`` and ``--cfg`` options, for the children of a run or a host."""
    out = ["--zenoh-config", a.zenoh_config] if getattr(a, "zenoh_config", None) else []
    return out + [x for kv in getattr(a, "cfg", None) or [] for x in ("--cfg", kv)]


def cmd_secure_init(a: argparse.Namespace) -> int:
    from .secure import init

    hosts = [h for h in a.hosts.split(",") if h] if a.hosts else []
    sd = init(a.dir, uavs=a.uavs, hosts=hosts, monitors=a.monitors,
              router_addresses=a.router_address or ("localhost", "127.0.0.1"), days=a.days, force=a.force)
    print(f"antiflock secure: {sd.path}: a CA and {len(sd.identities())} identities ({sd._describe()}), "
          f"valid {a.days} days; the router's access control is in {sd.path / 'acl.json'}. Keep ca.key off the "
          f"machines that run processes (docs/security.md)", file=sys.stderr)
    print(str(sd.path))
    return 0


def _secure(a: argparse.Namespace) -> Any:
    """The secure directory of ``--secure``, or None."""
    if not getattr(a, "secure", None):
        return None
    from .secure import SecureDir

    return SecureDir.load(a.secure)


def _zenoh_conf(a: argparse.Namespace, mode: str, lease_ms: int | None = None, identity: str | None = None) -> Any:
    """The Zenoh configuration of this command's session: file, flags, then (secure mode)
    mutual TLS as ``identity`` (the router: its listening certificate and the ACL), then the
    ``--cfg`` overrides. In secure mode every endpoint is TLS (``tcp/`` is read as ``tls/``)."""
    from antiflock_agents.bus import zenoh_config

    overrides = []
    for item in a.cfg or []:
        if ":" not in item:
            raise ConfigError("--cfg", f"expected KEY:VALUE, got {item!r}")
        k, v = item.split(":", 1)
        overrides.append((k, v))
    connect, listen = list(a.connect or []), list(getattr(a, "listen", None) or [])
    sd = _secure(a)
    if sd is not None:
        from .secure import tls_endpoint

        try:
            connect, listen = [tls_endpoint(e) for e in connect], [tls_endpoint(e) for e in listen]
        except ValueError as exc:
            raise ConfigError("--connect", str(exc)) from None
        if identity is not None:
            overrides = (sd.router_config() if identity == "router" else sd.client_config(identity)) + overrides
    return zenoh_config(mode=mode, connect=connect, listen=listen, lease_ms=lease_ms, config_file=a.zenoh_config,
                        overrides=overrides)


def _logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _load_scenario_json(path: str) -> dict[str, Any]:
    """A resolved scenario file: bounded, strict JSON (its fields are checked by the reader)."""
    from antiflock_agents.errors import ProtocolError
    from antiflock_agents.wire import decode_json

    from .scenario import MAX_FILE_BYTES

    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError("--scenario", f"cannot read {path}: {exc.strerror}") from None
    try:
        data = decode_json(raw, "scenario", MAX_FILE_BYTES, nonfinite=True)  # fields are checked, named
    except ProtocolError as exc:
        raise ConfigError("--scenario", f"{path}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError("--scenario", f"{path} is not a JSON object")
    return data


def _check_speed(speed: float) -> None:
    from .scenario import MAX_SPEED

    if not (math.isfinite(speed) and 0 < speed <= MAX_SPEED):
        raise ConfigError("--speed", f"must be a number in (0, {MAX_SPEED:g}], got {speed!r}")


def _writable_dir(path: str | Path, flag: str) -> Path:
    """``path`` as a directory this process can write, created if missing; else one line."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".antiflock-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except FileExistsError:
        raise ConfigError(flag, f"{p} is not a directory") from None
    except NotADirectoryError:
        raise ConfigError(flag, f"{p} lies under a file, not a directory") from None
    except OSError as exc:
        raise ConfigError(flag, f"cannot write to {p}: {exc.strerror}") from None
    return p


def cmd_router(a: argparse.Namespace) -> int:
    from .router import serve

    conf = _zenoh_conf(a, "router", identity="router")
    listen = a.listen or []
    if _secure(a) is not None:
        from .secure import tls_endpoint

        listen = [tls_endpoint(e) for e in listen]
    return serve(conf, listen)


def cmd_world(a: argparse.Namespace) -> int:
    from sim_world.world_proc import EXIT_INCOMPLETE, WorldConfig, run_world

    from .scenario import preflight

    _logging(a.verbose)
    if a.scenario.endswith(".toml"):  # a scenario file; agents and hosts read its resolved JSON
        spec = load_scenario(a.scenario).spec
    else:
        from antiflock_agents.runtime import read_scenario

        spec = read_scenario(_load_scenario_json(a.scenario), a.run_id, f"{a.scenario}")
    preflight(spec)
    _check_speed(a.speed)
    conf = _zenoh_conf(a, "client", identity="world")
    out = _writable_dir(a.out, "--out")
    cfg = WorldConfig(run_id=a.run_id, out=out, clock=a.clock, speed=a.speed, wait_agents_s=a.wait_agents,
                      owner_pid=a.owner_pid)
    s = run_async(run_world(spec, cfg, conf), fast_loop=cfg.clock == "lockstep")
    print(f"antiflock world: {s['end_reason']} after {s['ticks']} ticks"
          + ("" if s["complete"] else f"; not complete: {'; '.join(s['incomplete_because'])}"), file=sys.stderr)
    if s["end_reason"] == "interrupted":
        return 130
    return 0 if s["complete"] else EXIT_INCOMPLETE


def cmd_agent(a: argparse.Namespace) -> int:
    from antiflock_agents.runtime import AgentConfig, run_agent

    _logging(a.verbose)
    conf = _zenoh_conf(a, "client", lease_ms=a.lease_ms, identity=f"agent-{a.id}")
    scenario = _load_scenario_json(a.scenario) if a.scenario else None
    cfg = AgentConfig(uav=a.id, run_id=a.run_id, scenario=scenario, world_timeout_s=a.world_timeout)
    return run_async(run_agent(cfg, conf))


def cmd_scenario_check(a: argparse.Namespace) -> int:
    bad = 0
    for path in a.files:
        try:
            sc = load_scenario(path)
        except ScenarioError as exc:
            print(str(exc), file=sys.stderr)
            bad += 1
            continue
        sp = sc.spec
        print(f"{path}: ok — {sp.name}: {sp.uavs} UAVs, {len(sp.obstacles)} obstacles, {len(sp.events)} events, "
              f"{sp.duration_s:g} s, engine {sc.engine} ({sc.clock})")
    return 1 if bad else 0


def cmd_experiment(a: argparse.Namespace) -> int:
    from .experiment import load_experiment, mean_curves, run_jobs, write_rows
    from .paper import comms_report, paper_report

    if a.spec in ("paper", "comms", "safety"):
        out = Path(a.out or f"runs/experiment-{a.spec}")
        if a.spec == "safety":
            from .paper import safety_report

            report = safety_report(out, seeds=a.seeds or 10, workers=a.workers or 2,
                                   distributed=not a.no_distributed)
        elif a.spec == "paper":
            report = paper_report(out, seeds=a.seeds or 10, workers=a.workers or 2,
                                  table1_runs=a.table1_runs, distributed=not a.no_distributed)
        else:
            report = comms_report(out, seeds=a.seeds or 3)
        print(str(report))
        return 0
    try:
        exp = load_experiment(a.spec)
    except ScenarioError as exc:
        print(f"antiflock: {exc}\nantiflock: nothing was started", file=sys.stderr)
        return 2
    out = Path(a.out or f"runs/experiment-{exp.name}")
    rows = run_jobs(exp.jobs, out, a.workers or exp.workers, label=exp.name)
    write_rows(rows, out / "results.csv")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_max = max(r["sim_time_s"] for r in rows)
    curves = mean_curves(out, exp.jobs, t_max)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for g, c in curves.items():
        if g != "_t":
            ax.plot(curves["_t"], 100 * c, label=g)
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), title=f"{exp.name}: mean cumulative coverage")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "coverage.png", dpi=110)
    plt.close(fig)
    engines = sorted({j.engine for j in exp.jobs})
    print(f"antiflock: {len(rows)} runs (engine {', '.join(engines)}) → {out}/results.csv, {out}/coverage.png",
          file=sys.stderr)
    groups = list(dict.fromkeys(r["group"] for r in rows))
    for g in groups:
        sel = [r for r in rows if r["group"] == g]
        t99 = [r["t99_s"] for r in sel if r["t99_s"] is not None]
        mean = f"{sum(t99) / len(t99):.1f} s" if t99 else "—"
        print(f"  {g}: {len(sel)} runs, {len(t99)} reached 99 %, mean t99 {mean}", file=sys.stderr)
    print(str(out / "results.csv"))
    return 0


def _web(a: argparse.Namespace) -> int:
    from antiflock_agents.bus import BusError

    from .web import WebMonitor

    replay = Path(a.run) if a.run and Path(a.run).is_dir() else None
    try:
        conf = None if replay else _zenoh_conf(a, "client", identity=a.identity)
        web = WebMonitor(a.port, conf=conf, run=None if replay else a.run, replay=replay)
    except (ConfigError, BusError, OSError) as exc:
        print(f"antiflock monitor: error: {exc}", file=sys.stderr)
        return 1
    print(f"antiflock monitor: http://127.0.0.1:{web.port}/ ({'replay of ' + str(replay) if replay else 'live'})",
          file=sys.stderr, flush=True)
    print(f"READY http://127.0.0.1:{web.port}/", flush=True)
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C (or SIGTERM) ends serving cleanly
        web.serve_forever()
    return 0


def cmd_monitor(a: argparse.Namespace) -> int:
    from antiflock_agents.bus import BusError

    from .monitor import monitor_live, show_finished

    if a.web:
        return _web(a)
    if a.run and Path(a.run).is_dir():
        return show_finished(Path(a.run))
    try:
        conf = _zenoh_conf(a, "client", identity=a.identity)
        return monitor_live(conf, a.run, frames=a.frames, plain=a.plain or not sys.stdout.isatty(),
                            wait_s=a.wait)
    except (ConfigError, BusError) as exc:
        print(f"antiflock monitor: error: {exc}", file=sys.stderr)
        return 1


def cmd_scenario_resolve(a: argparse.Namespace) -> int:
    """Write the resolved scenario JSON that world, agents and hosts read (for manual deployments)."""
    try:
        sc = load_scenario(a.file)
    except ScenarioError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    text = json.dumps(sc.spec.to_dict() | {"engine": "zenoh"}, indent=2) + "\n"
    if a.out:
        Path(a.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def cmd_host(a: argparse.Namespace) -> int:
    """A per-machine supervisor: starts this machine's agents and acts on them for the world."""

    from antiflock_agents.bus import open_session
    from antiflock_agents.keys import valid_host
    from antiflock_agents.runtime import fetch_scenario, read_scenario

    from .procs import ProcessGroup, python_cmd
    from .supervisor import Supervisor

    _logging(a.verbose)
    if not valid_host(a.name):
        raise ConfigError("--name", f"must match [A-Za-z0-9_.-]{{1,32}}, got {a.name!r:.40}")
    log_dir = _writable_dir(a.log_dir or f"host-{a.name}-logs", "--log-dir")
    conf = _zenoh_conf(a, "client", identity=f"host-{a.name}")
    if a.scenario:
        scenario_path = a.scenario
        scenario = _load_scenario_json(a.scenario)
    else:  # ask the world once; this host's agents read the copy (also after restarts)
        session = open_session(conf)
        try:
            scenario = fetch_scenario(session, a.run_id, a.world_timeout)
        finally:
            session.close()
        scenario_path = str(log_dir / "scenario.json")
        write_json_atomic(Path(scenario_path), scenario)
    spec = read_scenario(scenario, a.run_id, scenario_path)
    try:
        uavs = [int(u) for u in a.uavs.split(",")] if a.uavs else []
    except ValueError:
        raise ConfigError("--uavs", f"must be comma-separated UAV ids, got {a.uavs!r:.60}") from None
    for u in uavs:
        if not 0 <= u < spec.uavs:
            raise ConfigError("--uavs", f"UAV {u} does not exist in the scenario (ids 0…{spec.uavs - 1})")
    conn = [x for ep in a.connect or [] for x in ("--connect", ep)] + _zenoh_passthrough(a)
    sd = _secure(a)
    if sd is not None:  # each agent connects as itself: agent-<i>, checked before it is started
        for i in uavs:
            sd.check_identity(f"agent-{i}")
        conn += ["--secure", str(sd.path)]

    def agent_argv(i: int) -> list[str]:
        return python_cmd("agent", "--id", str(i), "--scenario", scenario_path, "--run-id", a.run_id,
                          "--lease-ms", str(a.lease_ms), *conn)

    stop = {"now": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.update(now=True))
    with ProcessGroup(log_dir, fixed_layout=a.fixed_layout, env=ENV.for_children()) as pg:
        sup = Supervisor(pg, a.run_id, conf, agent_argv, spec.events, uavs=uavs, host=a.name, spawns=a.spawn)
        try:
            for i in uavs:
                sup.start_agent(i)
            print(f"antiflock host {a.name}: agents {uavs} of run {a.run_id} (logs in {log_dir}/)", file=sys.stderr)
            while not stop["now"]:
                sup.serve(timeout=0.2)
                if uavs and a.exit_with_agents and all(not c.alive() for c in pg.children):
                    break
        finally:
            sup.close()
    return 0


def cmd_params(a: argparse.Namespace) -> int:
    if a.json:
        print(json.dumps(Params().to_dict(), indent=2))
        return 0
    for name, (default, doc) in Params.describe().items():
        print(f"{name:16} {default!s:>8}  {doc}")
    return 0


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
            v: float = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{'an integer' if integer else 'a number'} expected, "
                                             f"got {text!r:.40}") from None
        if not math.isfinite(v) or v > hi or (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a number'} in "
                                             f"{'(' if lo_open else '['}{lo:g}, {hi:g}], got {text!r:.40}")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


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
    r.add_argument("--seed", type=_number(0, 2**63, integer=True), default=None, help="random seed (default 1)")
    r.add_argument("--duration", type=_number(0, LIMITS["duration_s"], lo_open=True), default=None,
                   help="simulated seconds at most (default 1200)")
    r.add_argument("--target", type=_number(0, 1), default=None,
                   help="stop at this cumulative coverage (default 0.99; 0 runs the whole duration)")
    r.add_argument("--policy", choices=POLICIES, default=None, help="policy of every UAV")
    r.add_argument("--obstacles", choices=["none", "paper"], default=None,
                   help="paper: the three obstacles of §4.3")
    r.add_argument("--radio-latency", metavar="L", help="3t (ticks), 200ms, uniform:100-300ms or exp:150ms")
    r.add_argument("--radio-loss", type=_number(0, 1), metavar="P", help="Bernoulli loss per reception, 0..1")
    r.add_argument("--radio-bandwidth", type=_number(0, 1e12, lo_open=True), metavar="BPS",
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
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=cmd_run)

    ro = sub.add_parser("router", help="run an embedded Zenoh router")
    ro.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                    help="endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    _zenoh_args(ro)
    ro.set_defaults(func=cmd_router)

    w = sub.add_parser("world", help="run the world process (physics, radio, recording)")
    w.add_argument("--scenario", required=True,
                   help="scenario file (.toml) or resolved scenario JSON (a run directory's scenario.json)")
    w.add_argument("--run-id", type=_run_id, required=True, help="the run's namespace: antiflock/<run-id>/…")
    w.add_argument("--out", required=True, help="run directory to write")
    w.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    w.add_argument("--speed", type=_number(0, MAX_SPEED, lo_open=True), default=1.0)
    w.add_argument("--wait-agents", type=_number(0, 86400, lo_open=True), default=60.0,
                   help="seconds to wait for every agent (default 60)")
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
    ag.add_argument("-v", "--verbose", action="store_true")
    _zenoh_args(ag, connect_required=False)
    ag.set_defaults(func=cmd_agent)

    sc = sub.add_parser("scenario", help="scenario files")
    scs = sc.add_subparsers(dest="scenario_command", required=True)
    chk = scs.add_parser("check", help="validate scenario files without running them")
    chk.add_argument("files", nargs="+")
    chk.set_defaults(func=cmd_scenario_check)
    res = scs.add_parser("resolve", help="write the resolved scenario JSON for world, agents and hosts")
    res.add_argument("file")
    res.add_argument("--out", help="file to write (default: standard output)")
    res.set_defaults(func=cmd_scenario_resolve)

    ex = sub.add_parser("experiment", help="run a grid of scenarios × values × seeds (or: paper, comms)")
    ex.add_argument("spec", help="experiment file (TOML), or 'paper', 'comms' or 'safety' for the built-in studies")
    ex.add_argument("--out", help="output directory (default runs/experiment-<name>); rerun to resume")
    ex.add_argument("--workers", type=_number(1, 256, integer=True),
                    help="parallel single-process runs (default 2)")
    ex.add_argument("--seeds", type=_number(1, 10_000, integer=True),
                    help="paper/comms: seeds per point (default 10 / 3)")
    ex.add_argument("--table1-runs", type=_number(1, 10_000, integer=True), default=50,
                    help="paper: runs per Table 1 column (default 50)")
    ex.add_argument("--no-distributed", action="store_true", help="paper, safety: skip the distributed runs")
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
    si.add_argument("--days", type=_number(1, 36600, integer=True), default=365,
                    help="validity of the certificates (default 365)")
    si.add_argument("--force", action="store_true", help="replace an existing CA and all its certificates")
    si.set_defaults(func=cmd_secure_init)

    p = sub.add_parser("params", help="list the parameters and their defaults")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_params)
    return ap


T = TypeVar("T")


def run_async(main: Coroutine[Any, Any, T], *, fast_loop: bool = True, loop: str | None = None) -> T:
    """Run a world's or an agent's coroutine. With ``fast_loop``, on uvloop when it is
    installed (a libuv loop: less Python per wake-up, and every Zenoh sample costs one;
    about 8 % less CPU per distributed lockstep tick at N = 5, docs/benchmarks.md), else on
    asyncio's own loop; ``ANTIFLOCK_LOOP=asyncio`` (read once, by :func:`main`) picks
    asyncio's loop regardless (``loop`` overrides what was read). The realtime world asks
    for asyncio's loop: libuv's clock counts whole milliseconds and is read once per loop
    iteration, too coarse for radio delays and tick pacing."""
    factory: Callable[[], asyncio.AbstractEventLoop] | None = None
    if fast_loop and (ENV.loop if loop is None else loop) != "asyncio":
        try:
            import uvloop
        except ImportError:
            pass
        else:
            factory = uvloop.new_event_loop
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


#: commands that open Zenoh sessions, and the runtime their processes get (see main)
SESSION_COMMANDS = {"run", "router", "world", "agent", "host", "monitor", "experiment"}
#: commands whose long waits end on SIGTERM/SIGHUP as on Ctrl-C (the asyncio ones, the
#: router and the host handle signals themselves)
INTERRUPTIBLE = {"run", "monitor", "experiment"}


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, read the environment once, dispatch, and map every deliberate error
    (:class:`AntiflockError`) to one line on stderr and its exit status. Anything else is
    a bug and shows its traceback."""
    global ENV
    args = build_parser().parse_args(argv)
    ENV = Environment.read(os.environ)
    args.owner_pid = die_with_parent()  # reads and clears ANTIFLOCK_PARENT_PID
    # process-wide state this command sets, put back on the way out (main() may be called
    # in-process, by tests or by programs embedding antiflock)
    saved_runtime = os.environ.get(RUNTIME_ENV)
    saved_handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP)}
    if args.command in SESSION_COMMANDS:
        # Zenoh reads its runtime from the environment when the first session opens: set
        # the role's default unless the user chose one (docs/deploy.md, Environment)
        os.environ[RUNTIME_ENV] = ENV.zenoh_runtime or zenoh_runtime(args.command)
    if args.command in INTERRUPTIBLE:
        # SIGTERM (a CI timeout, `kill`, systemd) and SIGHUP (a closed terminal) end a command
        # the way Ctrl-C does, so the launcher stops its children and keeps the recording
        for sig in saved_handlers:
            signal.signal(sig, _interrupt)
    if args.command == "router" and not args.listen:
        args.listen = ["tcp/127.0.0.1:7447"]
    name = f"antiflock {args.command}" + (f" {args.id}" if args.command == "agent" else "")
    try:
        return _dispatch(args, name)
    finally:
        for sig, handler in saved_handlers.items():
            signal.signal(sig, handler)
        if saved_runtime is None:
            os.environ.pop(RUNTIME_ENV, None)
        else:
            os.environ[RUNTIME_ENV] = saved_runtime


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
