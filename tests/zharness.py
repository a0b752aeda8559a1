"""Integration-test harness: real processes over Zenoh on loopback.

Free ports picked at runtime, multicast scouting off (``zenoh_config``), a unique run
id per run, readiness awaited on events (a READY line, liveliness, telemetry), every
child stopped and reaped in ``finally``, and a check that none is left behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import secrets
import select
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from antiflock_agents.bus import BoundedQueue, Received, ZenohBus, open_session, zenoh_config
from antiflock_agents.keys import RunKeys
from antiflock_agents.mission import MissionSpec
from deploy.procs import ProcessGroup, live_processes, python_cmd
from sim_world.recording import write_json_atomic


def leftovers(marker: str) -> list[str]:
    """Command lines of live processes that mention ``marker``."""
    return [cmd for _, cmd in live_processes(marker)]


def leftover_pids(marker: str) -> list[int]:
    return [pid for pid, _ in live_processes(marker)]


async def wait_gone(pids: list[int]) -> None:
    """Until every one of these processes (not necessarily our children) has ended: one
    pidfd per process, readable when it terminates — an event, not a polling sleep."""
    loop = asyncio.get_running_loop()
    for pid in pids:
        try:
            fd = os.pidfd_open(pid)
        except ProcessLookupError:
            continue
        gone = loop.create_future()
        loop.add_reader(fd, lambda f=gone: f.done() or f.set_result(None))
        try:
            await gone
        finally:
            loop.remove_reader(fd)
            os.close(fd)


def kill_leftovers(marker: str) -> None:
    for pid in leftover_pids(marker):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


class Observer:
    """A Zenoh client in the test process, watching a run's telemetry."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.endpoint = endpoint
        self.keys = RunKeys(run_id)
        self.swarm: BoundedQueue[Received] = BoundedQueue(100_000, "drop_oldest")
        self.events: BoundedQueue[Received] = BoundedQueue(10_000)
        self.tick = -1
        self.seen_events: list[dict[str, Any]] = []

    async def __aenter__(self) -> Observer:
        self.bus = ZenohBus(zenoh_config(connect=[self.endpoint]))
        self.bus.subscribe(self.keys.telemetry_swarm, self.swarm)
        self.bus.subscribe(self.keys.telemetry_events, self.events)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.bus.close()

    async def until_tick(self, k: int) -> None:
        while self.tick < k:
            self.tick = json.loads((await self.swarm.get()).payload)["tick"]

    async def until_event(self, pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
        for e in self.seen_events:
            if pred(e):
                return e
        while True:
            e = json.loads((await self.events.get()).payload)
            self.seen_events.append(e)
            if pred(e):
                return e

    def publish(self, key: str, payload: bytes) -> None:
        self.bus.put(key, payload, "application/octet-stream")


class Stamped:
    """A plain Zenoh subscriber in the test process that keeps every sample with the
    timestamp it carries: ``(key, payload, (clock id, ns))``, ``None`` for an unstamped one.

    A Zenoh router stamps each sample without a timestamp as it arrives, from its one
    hybrid logical clock (never decreasing). Such a stamp is taken after the sample was
    published and before the router forwards it to anybody: a bound that a busy machine
    cannot bend, unlike the time this process happens to run the callback (a stall here
    can make two samples that were sent far apart look close together); only the system
    clock being stepped back in between could shrink a difference of two stamps. Read
    ``samples`` after leaving the ``with`` block (the session is closed: no more callbacks)."""

    def __init__(self, endpoint: str, keys: list[str]) -> None:
        self.endpoint = endpoint
        self.keys = keys
        self.samples: list[tuple[str, bytes, tuple[bytes, int] | None]] = []

    def _on_sample(self, sample: Any) -> None:  # on a Zenoh thread: one append
        ts = sample.timestamp
        stamp = None if ts is None else (bytes(ts.get_id()), ts.get_time_as_ntp64().as_nanos())
        self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), stamp))

    def __enter__(self) -> Stamped:
        self.session = open_session(zenoh_config(connect=[self.endpoint]))
        try:
            self.subs = [self.session.declare_subscriber(k, self._on_sample) for k in self.keys]
        except BaseException:
            self.session.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


async def exit_of(child: Any, timeout: float = 60.0) -> int:
    """The exit status of a child process, awaited for at most ``timeout`` s (TimeoutError).
    The wait in its thread ends by itself too: a thread still blocked on a child that never
    exits would keep the test's event loop from closing, and its ``finally`` from running."""
    try:
        return int(await asyncio.to_thread(child.popen.wait, timeout))
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"{child.name} did not exit within {timeout:g} s") from None


class Run:
    """One router (or a shared one), a world and N agents, all owned by ``pg``."""

    def __init__(self, tmp: Path, spec: MissionSpec, pg: ProcessGroup, endpoint: str, name: str = "run") -> None:
        self.spec = spec
        self.pg = pg
        self.endpoint = endpoint
        self.run_id = f"t-{secrets.token_hex(4)}"
        self.out = tmp / name
        self.out.mkdir(parents=True)
        self.scenario = self.out / "scenario.json"
        write_json_atomic(self.scenario, spec.to_dict())
        self.name = name

    def start_world(self, clock: str = "lockstep", speed: float = 1.0, *extra: str, name: str = "world") -> Any:
        return self.pg.start(f"{self.name}-{name}", python_cmd(
            "world", "--scenario", str(self.scenario), "--run-id", self.run_id, "--out", str(self.out),
            "--clock", clock, "--speed", str(speed), "--connect", self.endpoint, "--wait-agents", "60", *extra))

    def start_agent(self, i: int, lease_ms: int = 3000, scenario_file: bool = True, *extra: str,
                    name: str | None = None) -> Any:
        """``scenario_file=False``: the agent asks the world for the scenario over Zenoh."""
        given = ["--scenario", str(self.scenario)] if scenario_file else []
        return self.pg.start(f"{self.name}-{name or f'agent-{i}'}", python_cmd(
            "agent", "--id", str(i), *given, "--run-id", self.run_id,
            "--connect", self.endpoint, "--lease-ms", str(lease_ms), *extra))

    def start_all(self, clock: str = "lockstep") -> None:
        self.start_world(clock)
        for i in range(self.spec.uavs):
            self.start_agent(i)

    def child(self, name: str) -> Any:
        c = self.pg.get(f"{self.name}-{name}")
        assert c is not None
        return c

    async def wait_world(self, timeout: float) -> int:
        return await exit_of(self.child("world"), timeout)

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text())

    def events(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in (self.out / "events.jsonl").read_text().splitlines()]


def launcher_ready(proc: subprocess.Popen[str], timeout: float) -> tuple[str, str]:
    """Read the launcher's stderr until it names the run id and router (event, not sleep)."""
    deadline = time.monotonic() + timeout
    assert proc.stderr is not None
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], deadline - time.monotonic())
        if ready:
            line = proc.stderr.readline()
            if not line:
                break
            if line.startswith("antiflock: run id "):
                parts = line.split()
                return parts[3].rstrip(","), parts[5]
    raise TimeoutError("the launcher did not announce its run")


@contextlib.contextmanager
def cli_child(argv: list[str], leftovers_of: str | None = None,
              env: dict[str, str] | None = None) -> Iterator[subprocess.Popen[str]]:
    """A CLI process of the test with its stderr piped; on the way out it is killed and
    reaped, and so is anything still alive whose command line names ``leftovers_of``.
    ``env``: variables added to the test's environment. The child gets SIGINT at its
    default, as a terminal's foreground job does: a test suite run as a script's background
    job (``make test &``) ignores SIGINT, a child would inherit that, and Python then
    installs no Ctrl-C handler (the Ctrl-C tests would find nothing to interrupt)."""
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                                env={**os.environ, **env} if env else None)
    finally:
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        if proc.stderr:
            proc.stderr.close()
        if leftovers_of:
            kill_leftovers(leftovers_of)
