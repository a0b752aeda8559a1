"""Experiments on a Dask cluster: ``antiflock experiment … --cluster tcp://HOST:PORT``.

Each run is one task on an existing Dask scheduler (the optional extra ``antiflock[cluster]``
installs the ``distributed`` package). A worker runs it into a temporary directory of its own
machine — the workers need no file system shared with this one, only antiflock (and any
plug-in policy the runs use) installed — and sends back the run directory's files, compressed;
this process writes them under ``OUT/runs/<id>/``, checked (names, count, size) before anything
is written. A failed run comes back with its reason and traceback and is recorded like a local
one. A worker that dies takes its running task with it: the scheduler gives the task to another
worker (up to distributed's ``allowed-failures``, 3 by default; beyond that the run is failed).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import socket
import tempfile
import traceback
import zlib
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from antiflock_agents.errors import ConfigError, RunError

from .experiment import Job, Outcome, attempt, one_line

__all__ = ["CONNECT_TIMEOUT_S", "EXTRA", "check_address", "pack", "remote_attempt", "require_distributed",
           "run_on_cluster", "unpack"]

EXTRA = "antiflock[cluster]"
#: how long to wait for the scheduler to answer
CONNECT_TIMEOUT_S = 10.0
#: what one run may send back: files, bytes (uncompressed), path depth
MAX_FILES = 10_000
MAX_RUN_BYTES = 4 << 30
MAX_DEPTH = 8
_PART = re.compile(r"[A-Za-z0-9_.=+-]{1,200}")
_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?")


def check_address(text: str) -> str:
    """A Dask scheduler's address, ``tcp://HOST:PORT``, checked; else a :class:`ConfigError`
    naming ``--cluster``."""
    why = f"must be tcp://HOST:PORT (a Dask scheduler), got {text!r:.80}"
    try:
        u = urlsplit(text)
        port = u.port
    except ValueError:
        raise ConfigError("--cluster", why) from None
    host = u.hostname or ""
    host_ok = ":" in host if u.netloc.startswith("[") else bool(_HOST.fullmatch(host))  # [IPv6] or a name
    if (u.scheme != "tcp" or not host_ok or port is None or not 1 <= port <= 65535 or u.path or u.query
            or u.fragment or u.username is not None or u.password is not None):
        raise ConfigError("--cluster", why)
    return text


def require_distributed() -> Any:
    """The ``distributed`` module, or a one-line :class:`ConfigError` naming the extra."""
    try:
        import distributed
    except ImportError:
        raise ConfigError("--cluster", f"needs Dask's distributed package, which is not installed: "
                                       f"pip install '{EXTRA}'") from None
    return distributed


def pack(run_dir: Path) -> dict[str, bytes]:
    """Every regular file under ``run_dir``, by its relative POSIX path, zlib-compressed."""
    files: dict[str, bytes] = {}
    if run_dir.is_dir():
        for p in sorted(run_dir.rglob("*")):
            if p.is_file() and not p.is_symlink():
                files[p.relative_to(run_dir).as_posix()] = zlib.compress(p.read_bytes(), 1)
    return files


def _safe_path(rel: object) -> tuple[str, ...]:
    if not isinstance(rel, str):
        raise ValueError(f"a file name that is not text: {type(rel).__name__}")
    parts = tuple(rel.split("/"))
    if not 1 <= len(parts) <= MAX_DEPTH or any(p in (".", "..") or not _PART.fullmatch(p) for p in parts):
        raise ValueError(f"a file name that is not a plain relative path: {rel!r:.80}")
    return parts


def unpack(files: object, run_dir: Path) -> None:
    """Write a run's files (as :func:`pack` made them, from a worker) into ``run_dir``,
    replacing it whole: every name and size is checked first; nothing is written if one is
    wrong (:class:`ValueError`)."""
    if not isinstance(files, dict) or len(files) > MAX_FILES:
        raise ValueError("the worker sent no valid file table")
    budget = MAX_RUN_BYTES
    plain: dict[tuple[str, ...], bytes] = {}
    for rel, data in files.items():
        parts = _safe_path(rel)
        if not isinstance(data, bytes):
            raise ValueError(f"{rel}: not bytes")
        d = zlib.decompressobj()
        try:
            raw = d.decompress(data, budget + 1)
        except zlib.error as exc:
            raise ValueError(f"{rel}: not compressed data ({exc})") from None
        if len(raw) > budget or d.unconsumed_tail:
            raise ValueError(f"the run's files exceed {MAX_RUN_BYTES >> 30} GiB")
        budget -= len(raw)
        plain[parts] = raw
    incoming = run_dir.parent / f".incoming-{run_dir.name}-{secrets.token_hex(4)}"
    incoming.mkdir(parents=True)
    try:
        for parts, raw in plain.items():
            target = incoming.joinpath(*parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(raw)
        old = None
        if run_dir.exists():
            old = run_dir.parent / f".replaced-{run_dir.name}-{secrets.token_hex(4)}"
            run_dir.rename(old)
        incoming.rename(run_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(incoming, ignore_errors=True)


def remote_attempt(job: Job) -> tuple[Outcome, dict[str, bytes]]:
    """On a worker: the job into a temporary directory, and what came of it — the outcome and
    the run directory's files (a failed run's too: its logs say why)."""
    with tempfile.TemporaryDirectory(prefix="antiflock-run-") as tmp:
        out = attempt(job, tmp)
        if not out.ok:
            out = replace(out, detail=f"on worker host {socket.gethostname()} (pid {os.getpid()}):\n{out.detail}")
        return out, pack(Path(tmp) / "runs" / job.run_id)


def _shippable(job: Job) -> Job:
    """The job with its scenario file read here: the workers may not have the file."""
    if job.spec is not None:
        return job
    from .scenario import load_scenario

    return replace(job, spec=load_scenario(job.scenario).spec)


def run_on_cluster(jobs: Sequence[Job], root: Path, address: str, workers: int | None,
                   done: Callable[[Outcome], None], timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Every job on the Dask scheduler at ``address``, at most ``workers`` at a time (None: all
    submitted, the scheduler spreads them); ``done`` is called with each outcome here, after
    the run's files are written under ``root/runs/<id>/``."""
    distributed = require_distributed()
    check_address(address)
    try:
        client = distributed.Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise RunError(f"--cluster {address}: no Dask scheduler answered within {timeout_s:g} s "
                       f"({one_line(exc, 160)})") from None
    token = secrets.token_hex(4)
    queue = iter(jobs)
    running: dict[str, tuple[Job, Any]] = {}
    ac = distributed.as_completed(loop=client.loop)

    def submit() -> None:
        """The next job that can be sent; one whose scenario cannot be read here fails here."""
        for j in queue:
            try:
                shipped = _shippable(j)
            except Exception as exc:  # the scenario file is gone or broken: this run's failure
                done(Outcome(j.run_id, one_line(exc), "".join(traceback.format_exception(exc))))
                continue
            f = client.submit(remote_attempt, shipped, key=f"antiflock-{j.run_id}-{token}", pure=False)
            running[f.key] = (j, f)
            ac.add(f)
            return

    try:
        for _ in range(workers if workers is not None else len(jobs)):
            submit()
        for f in ac:
            j, _ = running.pop(f.key)
            try:
                result = f.result()
                if not (isinstance(result, tuple) and len(result) == 2 and isinstance(result[0], Outcome)):
                    raise ValueError("the worker sent something other than a run's outcome and files")
                out, files = result
                unpack(files, root / "runs" / j.run_id)
                # its own run id, and a reason of one bounded line, whatever the worker said
                out = Outcome(j.run_id, " ".join(str(out.reason).split())[:300], str(out.detail)[:1 << 20])
            except Exception as exc:  # the task was lost (KilledWorker …) or its files were refused
                out = Outcome(j.run_id, one_line(exc), "".join(traceback.format_exception(exc)))
            f.release()
            done(out)
            submit()
    finally:
        with contextlib.suppress(Exception):  # Ctrl-C or an error here: no task is left behind
            client.cancel([f for _, f in running.values()])
        client.close()
