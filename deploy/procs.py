"""Owned child processes: started through one helper, killed and reaped in ``finally``.

Children are started with ``subprocess`` (fork+exec: safe after Zenoh has started
threads, unlike a bare ``fork``), each in its own session so that a terminal's Ctrl-C
reaches only the launcher, which then stops them in order. Each child's stderr (and
stdout unless piped for a readiness line) goes to ``<log_dir>/<name>.log``.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from antiflock_agents.errors import RunError

__all__ = ["PARENT_ENV", "Child", "ProcessGroup", "compile_once", "cpu_seconds", "die_with_parent",
           "fixed_layout", "free_port", "python_cmd"]

#: set by :meth:`ProcessGroup.start` to the owner's pid; a child that sees it asks the
#: kernel for SIGTERM when that owner dies (even by SIGKILL) — see :func:`die_with_parent`
PARENT_ENV = "ANTIFLOCK_PARENT_PID"

_ADDR_NO_RANDOMIZE = 0x0040000  # <linux/personality.h>
_QUERY = 0xFFFFFFFF  # personality(0xffffffff) reads without changing


@contextlib.contextmanager
def fixed_layout(enabled: bool = True) -> Iterator[bool]:
    """A benchmarking switch, off unless asked for (``antiflock run --fixed-layout``): while
    inside, processes this thread starts run *without* address-space randomisation (Linux
    ``personality(ADDR_NO_RANDOMIZE)``, what ``setarch -R`` does), so that every antiflock
    process maps the interpreter, numpy and Zenoh at the same addresses. Seven or more Python
    processes taking turns on two cores then keep each other's address-indexed CPU state
    (branch targets, predictor history) useful: distributed lockstep ran 15–30 % faster at
    N = 5–20 on the 2-core VM (docs/benchmarks.md). It gives up a hardening of processes that
    parse network input, so it is never the default. The flag is per thread and inherited by
    children only; this process's own layout is untouched and the old value is restored on
    exit; a no-op off Linux. Yields whether the children get the fixed layout."""
    if not enabled or not sys.platform.startswith("linux"):
        yield False
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        old = int(libc.personality(ctypes.c_ulong(_QUERY)))
    except (OSError, AttributeError):
        yield False
        return
    if old == -1 or old & _ADDR_NO_RANDOMIZE or libc.personality(ctypes.c_ulong(old | _ADDR_NO_RANDOMIZE)) == -1:
        yield bool(old != -1 and old & _ADDR_NO_RANDOMIZE)
        return
    try:
        yield True
    finally:
        libc.personality(ctypes.c_ulong(old))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the caller retries if it is taken)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a live process, from /proc (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def die_with_parent(sig: int = signal.SIGTERM) -> int | None:
    """In a child of a :class:`ProcessGroup`: get ``sig`` when the owner dies, however it
    dies, so that nothing is left behind after a SIGKILL'ed launcher. Linux only (prctl
    PR_SET_PDEATHSIG); a no-op elsewhere or when not started by a ProcessGroup. Called by
    the child itself at start-up, never between fork and exec. Returns the owner's pid
    (``os.getppid() != owner`` later means the owner is gone). A process that may be
    stopped (an agent a scenario freezes: SIGSTOP) needs SIGKILL: a stopped process never
    acts on SIGTERM, and its owner, which would have sent SIGCONT first, is gone."""
    owner = os.environ.pop(PARENT_ENV, None)
    if owner is None or not owner.isdigit() or not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return None
    if os.getppid() != int(owner):  # the owner died before we asked: follow it now
        os.kill(os.getpid(), sig)
    return int(owner)


def live_processes(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of every live process but this one whose command line mentions
    ``marker`` (zombies excluded): what a run may have left behind."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if marker.encode() in raw and state != "Z":
            found.append((int(pid), raw.replace(b"\0", b" ").decode(errors="replace")))
    return found


_PACKAGES = ("antiflock_agents", "sim_world", "deploy")
_compiled = False


def compile_once() -> None:
    """Byte-compile antiflock's own packages into their usual ``__pycache__`` before the
    first child starts, once per process. A run starts N interpreters of the same code;
    where no bytecode is cached (an editable install under ``PYTHONDONTWRITEBYTECODE``, a
    fresh checkout) each of them would compile every module from source, 0.14 s of CPU of
    an agent's 0.47 s import on the 2-core VM (docs/benchmarks.md). So this writes the
    cache even when that variable is set — only for these three packages, only where
    Python itself would put it, atomically (concurrent launchers are safe), and only what
    is missing or stale. Where the directory is not writable nothing is written and the
    children compile for themselves, as before."""
    global _compiled
    if not _compiled:
        _compiled = True
        compile_packages(_PACKAGES)


def compile_packages(packages: Sequence[str]) -> None:
    """Write the bytecode cache of these packages (importable by this process) where it is
    missing or stale, whatever ``sys.dont_write_bytecode`` says; see :func:`compile_once`."""
    import compileall
    import importlib.util

    for pkg in packages:
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        for where in spec.submodule_search_locations:
            with contextlib.suppress(OSError):
                compileall.compile_dir(where, quiet=2)


# what every child gets unless the environment says otherwise: numpy's BLAS on one thread (an
# agent multiplies no matrices; a pool of BLAS threads per process costs start-up CPU)
CHILD_DEFAULTS = {"OPENBLAS_NUM_THREADS": "1"}


def python_cmd(*args: str) -> list[str]:
    """Run the antiflock CLI with this interpreter (works in a venv and uninstalled)."""
    return [sys.executable, "-m", "deploy.cli", *args]


@dataclass
class Child:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    _log: IO[bytes]

    @property
    def pid(self) -> int:
        return self.popen.pid

    cpu_s: float = 0.0  # last sampled CPU time (see sample_cpu)
    _unread: list[bytes] = field(default_factory=list)  # lines read past the one a wait_line returned
    _partial: bytes = b""  # the start of a line not yet complete

    def alive(self) -> bool:
        return self.popen.poll() is None

    def sample_cpu(self) -> None:
        v = cpu_seconds(self.pid) if self.alive() else None
        if v is not None:
            self.cpu_s = v

    def wait_line(self, predicate: Callable[[str], bool], timeout: float) -> str:
        """Read stdout lines (piped) until one satisfies ``predicate``; event-driven via select.
        Lines after the one returned are kept for the next call (a child may print several at once)."""
        assert self.popen.stdout is not None, "start(..., pipe_stdout=True) to wait for a line"
        deadline = time.monotonic() + timeout
        fd = self.popen.stdout.fileno()
        while True:
            while self._unread:
                text = self._unread.pop(0).decode(errors="replace")
                if predicate(text):
                    return text
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.name}: no readiness line within {timeout:g} s (see {self.log_path})")
            ready, _, _ = select.select([fd], [], [], left)
            if not ready:
                continue
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RunError(f"{self.name} exited with {self.popen.wait()} before it was ready "
                                   f"(see {self.log_path})")
            self._log.write(chunk)
            self._log.flush()
            *lines, self._partial = (self._partial + chunk).split(b"\n")
            self._unread.extend(lines)

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


class ProcessGroup:
    """Every child of a run. Leaving the ``with`` block stops and reaps all of them."""

    def __init__(self, log_dir: Path, *, fixed_layout: bool = False, env: dict[str, str] | None = None) -> None:
        """``fixed_layout``: start children without address-space randomisation (a
        benchmarking option, see :func:`fixed_layout`). ``env``: variables every child gets
        on top of this process's environment — except ``ZENOH_RUNTIME``, which a child gets
        only from ``env`` (this process's own is its role's default, not the child's)."""
        self.log_dir = Path(log_dir)
        self.fixed_layout = fixed_layout
        self.env = dict(env or {})
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, argv: Sequence[str], *, pipe_stdout: bool = False,
              env: dict[str, str] | None = None) -> Child:
        compile_once()
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")  # noqa: SIM115 - owned by the Child, closed in stop_all
        with fixed_layout(self.fixed_layout):
            popen = subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if pipe_stdout else log, stderr=log,
                start_new_session=True,
                env={**CHILD_DEFAULTS, **{k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}, **self.env,
                     **(env or {}),
                     "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())})
        child = Child(name, popen, log_path, log)
        self.children.append(child)
        return child

    def get(self, name: str) -> Child | None:
        for c in reversed(self.children):
            if c.name == name:
                return c
        return None

    def signal(self, name: str, sig: int) -> bool:
        c = self.get(name)
        if c is None or not c.alive():
            return False
        with contextlib.suppress(ProcessLookupError):
            os.kill(c.pid, sig)
        return True

    def stop(self, children: Sequence[Child], grace: float = 5.0) -> None:
        """SIGCONT (a frozen child cannot handle SIGTERM), SIGTERM, wait, then SIGKILL; reap all."""
        living = [c for c in children if c.alive()]
        for c in living:
            with contextlib.suppress(ProcessLookupError):
                os.kill(c.pid, signal.SIGCONT)
                os.kill(c.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for c in living:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        for c in children:
            if c.alive():
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.pid, signal.SIGKILL)
            c.popen.wait()
            if c.popen.stdout is not None:
                c.popen.stdout.close()
            c._log.close()

    def stop_all(self, grace: float = 5.0) -> None:
        self.stop(self.children, grace)
