"""What each ``antiflock`` command does: one function per command, called by
:func:`deploy.cli.main` with the parsed arguments (``a.env`` is the environment, read once).
Deliberate errors are raised (``AntiflockError``); ``main`` maps them to one line and an exit
status, in one place."""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import logging
import math
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from antiflock_agents.errors import ConfigError, ScenarioError
from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from sim_world.recording import write_json_atomic

from .environment import run_async
from .scenario import Scenario, load_scenario

__all__ = ["cmd_agent", "cmd_experiment", "cmd_host", "cmd_monitor", "cmd_params", "cmd_policy_check",
           "cmd_policy_list", "cmd_router", "cmd_run", "cmd_scenario_check", "cmd_scenario_resolve", "cmd_secure_init",
           "cmd_world"]


def _scenario_from_args(a: argparse.Namespace) -> Scenario:
    """The scenario file (or the paper's defaults), then the command line's settings, in one
    pass through the settings schema (deploy/settings.py): the flags first, ``--set`` last."""
    from .settings import apply_settings, parse_text

    sc = load_scenario(a.scenario) if a.scenario else Scenario(MissionSpec())
    flags: list[tuple[str, Any]] = [(name, getattr(a, attr)) for attr, name in (
        ("uavs", "uavs"), ("seed", "seed"), ("duration", "duration_s"), ("deadline", "deadline_s"),
        ("policy", "policy"), ("radio_loss", "radio.loss"), ("radio_bandwidth", "radio.bandwidth_bps"),
        ("radio_latency", "radio.latency")) if getattr(a, attr) is not None]
    if a.target is not None:
        flags.append(("stop_coverage", None if a.target <= 0 else a.target))
    if a.obstacles is not None:
        flags.append(("obstacles", PAPER_OBSTACLES if a.obstacles == "paper" else ()))
        if not a.scenario:
            flags.append(("name", "paper-obstacles" if a.obstacles == "paper" else "paper"))
    spec = apply_settings(sc.spec, flags, where="")
    spec = apply_settings(spec, list(a.set or []), parse=parse_text)
    return replace(sc, spec=spec, engine=a.engine or sc.engine, clock=a.clock or sc.clock,
                   speed=a.speed if a.speed is not None else sc.speed)

def cmd_run(a: argparse.Namespace) -> int:
    from sim_world.engine import InprocEngine

    from .launcher import run_distributed
    from .plots import plot_run
    from .progress import Progress
    from .scenario import preflight

    cp = None
    if a.resume:  # a killed lockstep run, continued with its own scenario
        given = [f"--{k.replace('_', '-')}" for k in (
            "scenario", "engine", "clock", "uavs", "seed", "duration", "deadline", "policy", "radio_loss",
            "radio_bandwidth", "radio_latency", "target", "obstacles", "set", "out", "speed")
            if getattr(a, k, None) not in (None, [], False)]
        if given:
            raise ConfigError(given[0], "cannot be given with --resume: the run continues with its own scenario")
        out, spec, cp = _resumable(a.resume)
        _zenoh_conf(a, "client")
        engine, clock, speed = "zenoh", "lockstep", 1.0
        print(f"antiflock: resuming {out}/ after tick {cp.tick} ({spec.uavs} UAVs, seed {spec.seed})",
              file=sys.stderr)
    else:
        sc = _scenario_from_args(a)
        engine, clock, speed = sc.engine, sc.clock, sc.speed
        if engine == "inproc" and (clock != "lockstep" or a.connect or a.secure):
            raise ConfigError("engine", "--clock realtime, --connect and --secure need --engine zenoh")
        spec = sc.spec
        preflight(spec)
        if engine == "zenoh":
            _zenoh_conf(a, "client")  # the Zenoh options the children get: checked here, before they start
            sd = _secure(a)
            if sd is not None:  # every identity the run needs, checked before anything starts
                for who in ("router", "world", "host-local", *(f"agent-{i}" for i in range(spec.max_uavs))):
                    sd.check_identity(who)
            from .launcher import MAX_PROCESSES

            _check_speed(speed)
            if spec.max_uavs > MAX_PROCESSES:
                raise ConfigError("--uavs", f"{spec.max_uavs} agent processes exceed the limit of {MAX_PROCESSES} on "
                                            f"one machine (use --engine inproc, or hosts on several machines)")
        out = _writable_dir(a.out if a.out else Path("runs") / (
            _dt.datetime.now().strftime("%Y%m%d-%H%M%S") + f"-{spec.name}-n{spec.uavs}-s{spec.seed}-{engine}"),
            "--out")
        print(f"antiflock: {spec.name}: {spec.uavs} UAVs, seed {spec.seed}, engine {engine}"
              f"{f' ({clock})' if engine == 'zenoh' else ''}, writing {out}/", file=sys.stderr)
    prog = Progress(target=spec.stop_coverage or 1.0)
    try:
        if engine == "inproc":
            s = InprocEngine(spec, out=out, progress=None if a.quiet else prog).run().summary
        else:
            s = run_distributed(spec, out, clock=clock, speed=speed, connect=a.connect or (),
                                progress=None if a.quiet else prog.simple, fixed_layout=a.fixed_layout,
                                zenoh_args=_zenoh_passthrough(a), child_env=a.env.for_children(),
                                secure=_secure(a), run_id=a.run_id, resume=cp)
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

def _resumable(run_dir: str) -> tuple[Path, MissionSpec, Any]:
    """A killed lockstep run directory: its scenario and its checkpoint, both checked."""
    from antiflock_agents.runtime import read_scenario
    from sim_world.checkpoint import read_checkpoint

    out = Path(run_dir)
    if not out.is_dir():
        raise ConfigError("--resume", f"{run_dir}: not a run directory")
    cp = read_checkpoint(out)
    spec = read_scenario(_load_scenario_json(str(out / "scenario.json")), None, str(out / "scenario.json"))
    return out, spec, cp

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
    from sim_world.recording import read_regular

    from .scenario import MAX_FILE_BYTES

    try:
        raw = read_regular(path, MAX_FILE_BYTES)  # a FIFO or a device is refused, not read for ever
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
    cp = None
    if a.resume:
        if a.scenario or a.out:
            raise ConfigError("--scenario" if a.scenario else "--out", "cannot be given with --resume: the run "
                                                                        "continues in its directory, with its scenario")
        if a.clock != "lockstep":
            raise ConfigError("--clock", "only a lockstep run can be resumed")
        out, spec, cp = _resumable(a.resume)
        print(f"antiflock world: resuming {out}/ after tick {cp.tick}: start its agents with --resume-at {cp.tick}",
              file=sys.stderr)
    else:
        if not a.scenario or not a.out:
            raise ConfigError("--scenario" if not a.scenario else "--out", "is required (or --resume RUN-DIR)")
        if a.scenario.endswith(".toml"):  # a scenario file; agents and hosts read its resolved JSON
            spec = load_scenario(a.scenario, load_policies=False).spec  # the world only relays their beacons
        else:
            from antiflock_agents.runtime import read_scenario

            spec = read_scenario(_load_scenario_json(a.scenario), a.run_id, f"{a.scenario}")
        out = _writable_dir(a.out, "--out")
    preflight(spec, policies=False)
    _check_speed(a.speed)
    conf = _zenoh_conf(a, "client", lease_ms=a.lease_ms, identity="world")
    cfg = WorldConfig(run_id=a.run_id, out=out, clock=a.clock, speed=a.speed, wait_agents_s=a.wait_agents,
                      owner_pid=a.owner_pid, router_grace_s=a.router_grace, checkpoint_every=a.checkpoint_every,
                      resume=cp)
    s = run_async(run_world(spec, cfg, conf), fast_loop=cfg.clock == "lockstep", loop=a.env.loop)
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
    cfg = AgentConfig(uav=a.id, run_id=a.run_id, scenario=scenario, world_timeout_s=a.world_timeout,
                      world_grace_s=a.world_grace, resume_at=a.resume_at, restarted=a.restarted)
    return run_async(run_agent(cfg, conf), loop=a.env.loop)

def cmd_policy_check(a: argparse.Namespace) -> int:
    """The conformance kit on one policy (deploy/conformance.py): the report on standard
    output, exit 0 when every property holds, 1 otherwise."""
    from .conformance import check_policy
    from .settings import _option_default, _option_text

    options = {}
    for item in a.option or []:
        key, eq, value = item.partition("=")
        if not eq or not key.isidentifier():
            raise ConfigError("--option", f"must be KEY=VALUE, got {item!r:.60}")
        options[key] = _option_text(value, _option_default(a.name, key))
    report = check_policy(a.name, options=options, budget_ms=a.budget_ms)
    print(report.format())
    return 0 if report.ok else 1


def cmd_policy_list(a: argparse.Namespace) -> int:
    from antiflock_agents.policy import BUILTIN, _entry_points

    eps = _entry_points()
    for name in BUILTIN:
        print(f"{name}  (built in)")
    for name in sorted(set(eps) - set(BUILTIN)):
        dist = eps[name].dist
        print(f"{name}  ({eps[name].value}, from {dist.name if dist is not None else 'an installed package'})")
    return 0


def cmd_scenario_check(a: argparse.Namespace) -> int:
    bad = 0
    for path in a.files:
        try:
            sc = load_scenario(path, load_policies=False)  # checking a file runs no code (policy check does)
        except ScenarioError as exc:
            print(str(exc), file=sys.stderr)
            bad += 1
            continue
        sp = sc.spec
        print(f"{path}: ok — {sp.name}: {sp.uavs} UAVs, {len(sp.obstacles)} obstacles, {len(sp.events)} events, "
              f"{sp.duration_s:g} s, engine {sc.engine} ({sc.clock})")
    return 1 if bad else 0

def cmd_experiment(a: argparse.Namespace) -> int:
    """An experiment file or a built-in study, here or on a Dask cluster (``--cluster``).
    Runs that fail are listed and the command exits 1, after every other run was carried
    out (:class:`~deploy.experiment.SweepFailed`); running it again retries them."""
    from .experiment import load_experiment, raise_failures, run_experiment

    if a.cluster is not None:  # before anything runs: the extra is installed
        from .cluster import require_distributed

        require_distributed()

    def workers(default: int) -> int | None:
        """--workers, else the local default; on a cluster, as many as it takes."""
        return a.workers if a.workers is not None else (None if a.cluster else default)

    if a.spec in ("paper", "comms", "safety", "policies"):
        out = Path(a.out or f"runs/experiment-{a.spec}")
        if a.spec == "policies":
            from .policy_study import policies_report

            report = policies_report(out, seeds=a.seeds or 10, workers=workers(2),
                                     distributed=not a.no_distributed, cluster=a.cluster)
        elif a.spec == "safety":
            from .paper import safety_report

            report = safety_report(out, seeds=a.seeds or 10, workers=workers(2),
                                   distributed=not a.no_distributed, cluster=a.cluster)
        elif a.spec == "paper":
            from .paper import paper_report

            report = paper_report(out, seeds=a.seeds or 10, workers=workers(2),
                                  table1_runs=a.table1_runs, distributed=not a.no_distributed, cluster=a.cluster)
        else:
            from .comms_study import comms_report

            report = comms_report(out, seeds=a.seeds or 20, workers=workers(2),
                                  distributed=not a.no_distributed, cluster=a.cluster)
        print(str(report))
        return 0
    exp = load_experiment(a.spec)
    out = Path(a.out or f"runs/experiment-{exp.name}")
    rows, lines = run_experiment(exp, out, a.workers, cluster=a.cluster)
    engines = sorted({j.engine for j in exp.jobs})
    where = f" on {a.cluster}" if a.cluster else ""
    print(f"antiflock: {len(rows)} runs (engine {', '.join(engines)}){where} → {out}/results.csv, "
          f"{out}/coverage.png", file=sys.stderr)
    for line in lines:
        print(f"  {line}", file=sys.stderr)
    print(str(out / "results.csv"))
    raise_failures(rows)
    return 0

def _web(a: argparse.Namespace) -> int:
    from .web import WebMonitor

    replay = Path(a.run) if a.run and Path(a.run).is_dir() else None
    conf = None if replay else _zenoh_conf(a, "client", identity=a.identity)
    try:
        web = WebMonitor(a.port, conf=conf, run=None if replay else a.run, replay=replay)
    except OSError as exc:
        raise ConfigError("--port", f"cannot serve on 127.0.0.1:{a.port}: {exc.strerror or exc}") from None
    print(f"antiflock monitor: http://127.0.0.1:{web.port}/ ({'replay of ' + str(replay) if replay else 'live'})",
          file=sys.stderr, flush=True)
    print(f"READY http://127.0.0.1:{web.port}/", flush=True)
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C (or SIGTERM) ends serving cleanly
        web.serve_forever()
    return 0

def cmd_nemesis(a: argparse.Namespace) -> int:
    import asyncio

    from .nemesis import make_schedule, run_nemesis

    make_schedule(a.seed, a.duration, a.uavs, a.faults)  # its errors before anything starts
    out = _writable_dir(a.out or Path("runs") / f"nemesis-{a.seed}-{_dt.datetime.now():%Y%m%d-%H%M%S}", "--out")
    print(f"antiflock nemesis: seed {a.seed}, {a.uavs} UAVs, {a.duration:g} s, {a.faults} faults, writing {out}/",
          file=sys.stderr)
    try:
        r = asyncio.run(run_nemesis(a.seed, a.duration, a.uavs, a.faults, out))
    except KeyboardInterrupt:
        print(f"antiflock nemesis: interrupted; what was recorded is in {out}/", file=sys.stderr)
        return 130
    bad = {k: v for k, v in r["invariants"].items() if v != "ok"}
    print(f"antiflock nemesis: {sum(r['faults_injected'].values())} faults injected "
          f"({', '.join(f'{k} {v}' for k, v in sorted(r['faults_injected'].items()))}), "
          f"{r['ticks_recorded']}/{r['ticks_expected']} ticks recorded, data lost: {r['data_lost']}, "
          f"{r['wall_s']:g} s wall; " + ("every invariant holds" if not bad else
                                         "; ".join(f"{k}: {v[0]}" for k, v in bad.items())), file=sys.stderr)
    print(str(out / "nemesis.json"))
    return 0 if r["ok"] else 3

def cmd_monitor(a: argparse.Namespace) -> int:
    from .monitor import monitor_live, show_finished

    if a.web:
        return _web(a)
    if a.run and Path(a.run).is_dir():
        return show_finished(Path(a.run))
    conf = _zenoh_conf(a, "client", identity=a.identity)
    return monitor_live(conf, a.run, frames=a.frames, plain=a.plain or not sys.stdout.isatty(), wait_s=a.wait)

def cmd_scenario_resolve(a: argparse.Namespace) -> int:
    """Write the resolved scenario JSON that world, agents and hosts read (for manual deployments)."""
    sc = load_scenario(a.file)
    text = json.dumps(sc.spec.to_dict() | {"engine": "zenoh", "clock": sc.clock, "speed": sc.speed}, indent=2) + "\n"
    if a.out:
        Path(a.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0

def _host_uavs(text: str, count: int) -> list[int]:
    """``--uavs`` of a host: comma-separated ids, each in ASCII digits, of a UAV the scenario
    flies (or spawns), each once."""
    from .launcher import MAX_PROCESSES
    from .settings import number_text

    uavs: dict[int, None] = {}  # in the order given, each once
    for part in text.split(",") if text else []:
        try:
            u = int(number_text(part, integer=True))
        except ValueError:
            raise ConfigError("--uavs", f"must be comma-separated UAV ids, got {part!r:.30} in {text!r:.40}") from None
        if not 0 <= u < count:
            raise ConfigError("--uavs", f"UAV {u} does not exist in the scenario (ids 0…{count - 1})")
        if u in uavs:
            raise ConfigError("--uavs", f"UAV {u} is listed twice")
        uavs[u] = None
    if len(uavs) > MAX_PROCESSES:
        raise ConfigError("--uavs", f"{len(uavs)} agent processes exceed the limit of {MAX_PROCESSES} on one machine")
    return list(uavs)


def cmd_host(a: argparse.Namespace) -> int:
    """A per-machine supervisor: starts this machine's agents and acts on them for the world."""

    from antiflock_agents.bus import open_session
    from antiflock_agents.keys import valid_host
    from antiflock_agents.runtime import fetch_scenario, read_scenario

    from .procs import ProcessGroup, python_cmd
    from .supervisor import Supervisor, resume_options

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
    uavs = _host_uavs(a.uavs, spec.uavs)
    conn = [x for ep in a.connect or [] for x in ("--connect", ep)] + _zenoh_passthrough(a)
    sd = _secure(a)
    if sd is not None:  # each agent connects as itself: agent-<i>, checked before it is started
        for i in uavs:
            sd.check_identity(f"agent-{i}")
        conn += ["--secure", str(sd.path)]

    again = resume_options(uavs, a.resume_at)

    def agent_argv(i: int) -> list[str]:
        return python_cmd("agent", "--id", str(i), "--scenario", scenario_path, "--run-id", a.run_id,
                          "--lease-ms", str(a.lease_ms), *again(i), *conn)

    stop = {"now": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.update(now=True))
    with ProcessGroup(log_dir, fixed_layout=a.fixed_layout, env=a.env.for_children()) as pg:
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
        failed = _failed_agents(pg, sup)
    rejected = sup.rejected.as_dict()
    if rejected or sup.dropped:
        print(f"antiflock host {a.name}: requests rejected {rejected}" + (f", {sup.dropped} dropped (inbox full)"
                                                                            if sup.dropped else ""), file=sys.stderr)
    if failed:
        print(f"antiflock host {a.name}: {'; '.join(failed[:10])} (see {log_dir}/)", file=sys.stderr)
        return 1
    return 0


def _failed_agents(pg: Any, sup: Any) -> list[str]:
    """The agents of a host whose last process ended other than by the end of the run (exit
    0) or by a scripted kill (SIGKILL from its supervisor): refused, crashed, signalled."""
    out = []
    for c in pg.children:
        if not c.name.startswith("agent-") or c is not pg.get(c.name):
            continue  # a process a scripted restart replaced
        rc = c.popen.poll()
        uav = int(c.name.split("-", 1)[1])
        if rc not in (None, 0) and not (rc == -signal.SIGKILL and ("kill", uav) in sup.actions):
            out.append(f"agent {uav} exited with status {rc}")
    return out

def cmd_params(a: argparse.Namespace) -> int:
    if a.json:
        print(json.dumps(Params().to_dict(), indent=2))
        return 0
    for name, (default, doc) in Params.describe().items():
        print(f"{name:16} {default!s:>8}  {doc}")
    return 0
