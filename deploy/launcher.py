"""``antiflock run --engine zenoh``: router, world and N agents as real processes.

The launcher embeds nothing but a process group: it starts a router (unless given
``connect`` endpoints), the world and the agents, serves the world's failure-injection
requests as the run's supervisor, and waits for the world to end the mission; then it
tears everything down — on success, on Ctrl-C (or SIGTERM/SIGHUP), and when the world
dies. Agents that die are the world's business (their UAVs fail; the run is then not
complete unless the scenario killed them). The world waits for every agent's liveliness
token before tick 0, so readiness is event-driven end to end.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import secrets
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from antiflock_agents.bus import zenoh_config
from antiflock_agents.errors import BusError, ConfigError, RunError
from antiflock_agents.mission import MissionSpec
from sim_world.recording import write_json_atomic
from sim_world.world_proc import EXIT_INCOMPLETE

from .procs import ProcessGroup, free_port, python_cmd
from .supervisor import Supervisor, resume_options

if TYPE_CHECKING:
    from sim_world.checkpoint import Checkpoint

    from .secure import SecureDir

__all__ = ["MAX_PROCESSES", "make_run_id", "run_distributed", "start_router"]


#: agent processes one launcher starts at most (one machine; larger swarms: --engine inproc,
#: or hosts on several machines)
MAX_PROCESSES = 1000


def make_run_id() -> str:
    return _dt.datetime.now().strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)


def _last_metrics(out: Path) -> tuple[float, float] | None:
    """(t, coverage) of the last complete metrics row, for the progress line."""
    try:
        with open(out / "metrics.csv", "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 512))
            lines = f.read().decode(errors="replace").splitlines()
        for line in reversed(lines):
            parts = line.split(",")
            if len(parts) >= 3 and parts[0].isdigit():
                return float(parts[1]), float(parts[2])
    except OSError:
        pass
    return None


def start_router(pg: ProcessGroup, attempts: int = 5, secure: Path | None = None) -> str:
    """An embedded router on a free loopback port; returns its endpoint once it is listening.
    ``secure``: a secure directory (mutual TLS and the access control of docs/security.md)."""
    for attempt in range(attempts):  # a free port can be taken between probe and bind
        ep = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"
        extra = ["--secure", str(secure)] if secure else []
        router = pg.start("router" if attempt == 0 else f"router-{attempt}",
                          python_cmd("router", "--listen", ep, *extra), pipe_stdout=True)
        try:
            router.wait_line(lambda s: s.startswith("READY"), timeout=20)
            return ep
        except (TimeoutError, RunError):
            pg.stop([router], grace=1)
    raise RunError(f"could not start a router (see {pg.log_dir})")


def run_distributed(spec: MissionSpec, out: Path, *, clock: str = "lockstep", speed: float = 1.0,
                    connect: Sequence[str] = (), run_id: str | None = None, lease_ms: int = 3000,
                    progress: Callable[[float, float], None] | None = None, fixed_layout: bool = False,
                    zenoh_args: Sequence[str] = (), child_env: dict[str, str] | None = None,
                    secure: SecureDir | None = None, resume: Checkpoint | None = None) -> dict[str, Any]:
    """Fly ``spec`` with real processes; returns the world's final summary (``complete``
    says whether the run ended as its scenario says). ``fixed_layout``: children without
    address-space randomisation (a benchmarking option). ``zenoh_args``: ``--zenoh-config``
    and ``--cfg`` options every child is started with. Raises :class:`RunError` when the
    run could not be carried out (the world died, or wrote no summary). ``secure``: every
    process with its own identity from that secure directory (the launcher's supervisor is
    ``host-local``), over mutual TLS, the embedded router enforcing the access control.
    ``resume``: continue the lockstep run directory ``out`` from this checkpoint (its world
    rebuilds the state, every UAV's first process too; the logs go to ``logs-resume-<tick>``)."""
    if spec.max_uavs > MAX_PROCESSES:
        raise ConfigError("uavs", f"{spec.max_uavs} agent processes exceed the limit of {MAX_PROCESSES} on one "
                                  f"machine (use --engine inproc, or hosts on several machines)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_id = run_id or make_run_id()
    scenario_path = out / "scenario.json"
    if resume is None:
        write_json_atomic(scenario_path, spec.to_dict() | {"engine": "zenoh", "clock": clock, "speed": speed})
    logs = out / ("logs" if resume is None else f"logs-resume-{resume.tick}")
    again = resume_options(range(spec.uavs), resume.tick if resume is not None else None)
    with ProcessGroup(logs, fixed_layout=fixed_layout, env=child_env) as pg:
        endpoints = list(connect) or [start_router(pg, secure=secure.path if secure else None)]
        if secure is not None:
            from .secure import tls_endpoint

            endpoints = [tls_endpoint(ep) for ep in endpoints]
        print(f"antiflock: run id {run_id}, router {' '.join(endpoints)}", file=sys.stderr)
        conn: list[str] = list(zenoh_args) + (["--secure", str(secure.path)] if secure else [])
        for ep in endpoints:
            conn += ["--connect", ep]

        def agent_argv(i: int) -> list[str]:
            return python_cmd("agent", "--id", str(i), "--scenario", str(scenario_path), "--run-id", run_id,
                              "--lease-ms", str(lease_ms), *again(i), *conn)

        try:  # first: it is also the check that the routers can be reached
            sup = Supervisor(pg, run_id, zenoh_config(connect=endpoints, overrides=secure.client_config("host-local")
                                                      if secure else ()), agent_argv, spec.events)
        except BusError as exc:
            raise BusError(f"{exc} — is a router listening there? (nothing was started)") from None
        world = None
        try:
            how = (["--resume", str(out)] if resume is not None
                   else ["--scenario", str(scenario_path), "--out", str(out)])
            world = pg.start("world", python_cmd("world", *how, "--run-id", run_id, "--clock", clock,
                                                 "--speed", str(speed), *conn))
            for i in range(spec.uavs):
                sup.start_agent(i)
            last_shown = 0.0
            while world.alive():
                sup.serve(timeout=0.05)  # failure injection requests from the world
                for c in pg.children:
                    c.sample_cpu()
                if progress and time.monotonic() - last_shown > 0.25:
                    last_shown = time.monotonic()
                    lm = _last_metrics(out)
                    if lm:
                        progress(*lm)
        except BaseException:
            # Ctrl-C or an error here: stop the world first so that it closes its recording
            # (it ends the run as "interrupted"), then everybody else (the with-block)
            if world is not None:
                pg.stop([world], grace=10)
            raise
        finally:
            sup.close()
        agents = [c for c in (pg.get(f"agent-{i}") for i in range(spec.max_uavs)) if c is not None]
        rc = world.popen.returncode
        # agents leave on the world's "ended"; give them a moment, then stop the rest
        deadline = time.monotonic() + 10
        for a in agents:
            while a.alive() and time.monotonic() < deadline:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    a.popen.wait(timeout=0.2)
        pg.stop_all()
        if rc not in (0, EXIT_INCOMPLETE):
            raise RunError(f"the world exited with status {rc}:\n{world.tail()}")
    summary_path = out / "summary.json"
    if not summary_path.exists():
        raise RunError(f"the world wrote no summary (see {out / 'logs'})")
    summary: dict[str, Any] = json.loads(summary_path.read_text())
    summary["agent_exit_codes"] = {a.name: a.popen.returncode for a in agents}
    summary["supervisor_actions"] = [f"{a} {u}" for a, u in sup.actions]
    summary["supervisor_rejected"] = sup.rejected.as_dict()
    routers = [c for c in pg.children if c.name.startswith("router")]
    summary["cpu_s"] = {  # sampled every 0.25 s while the world ran (start-up included)
        "world": round(world.cpu_s, 3), "router": round(sum(c.cpu_s for c in routers), 3),
        "agents_total": round(sum(c.cpu_s for c in pg.children if c.name.startswith("agent-")), 3),
    }
    write_json_atomic(summary_path, summary)
    print(f"antiflock: run {run_id}: world and {len(agents)} agents stopped", file=sys.stderr)
    return summary
