"""The run directory, written as the run goes so that a dead run keeps its ticks.

Files (see docs/outputs.md):
``scenario.json`` resolved mission; ``metrics.csv`` one row per tick;
``trajectory.csv`` one row per UAV per tick; ``events.jsonl`` one event per line;
``summary.json`` rewritten atomically every ``summary_every`` ticks and at the end
(``"complete": false`` until the run ends); ``maps.npz`` the final coverage maps.
Every CSV/JSONL line is flushed at the end of its tick.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from antiflock_agents.errors import ConfigError

from .metrics import GroundTruth, TickMetrics

__all__ = ["RunRecorder", "finite", "open_regular", "read_csv", "read_regular", "write_json_atomic"]

METRICS_HEADER = "tick,t,coverage,instantaneous,alive,min_separation,out_of_area\n"
TRAJ_HEADER = "tick,t,uav,x,y,phi,w,alive,target_x,target_y\n"
RECORDED = ("metrics.csv", "trajectory.csv", "events.jsonl")  # the files a run appends to, tick by tick


def open_regular(path: Path | str, flags: int = os.O_RDONLY, *, links: bool = True) -> int:
    """A file descriptor of the regular file at ``path`` (``flags`` as for :func:`os.open`).
    Anything else is an OSError whose ``strerror`` says what it is: a directory, a FIFO or a
    device (opened without blocking, so a FIFO with no writer does not stall the caller), and
    with ``links=False`` a symbolic link — for files a run will cut and append to, which
    must be the run directory's own."""
    try:
        fd = os.open(path, flags | os.O_NONBLOCK | (0 if links else os.O_NOFOLLOW))
    except OSError as exc:
        if exc.errno == errno.ELOOP and not links:
            raise OSError(errno.ELOOP, "a symbolic link, not a file of the run directory itself") from None
        if exc.errno == errno.ENXIO:  # a FIFO opened for writing, with no reader
            raise OSError(errno.ENXIO, "a FIFO, not a regular file") from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a file")
            raise OSError(errno.EINVAL, f"{kind}, not a regular file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_regular(path: Path | str, max_bytes: int, *, links: bool = True) -> bytes:
    """At most ``max_bytes`` + 1 bytes of the regular file at ``path`` (a caller that gets
    more refuses the file as too large): see :func:`open_regular` for what is refused."""
    fd = open_regular(path, links=links)
    with os.fdopen(fd, "rb") as f:
        return f.read(max_bytes + 1)


def _num(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ""


def finite(data: Any, depth: int = 0) -> Any:
    """``data`` with every non-finite float replaced by None (JSON has no NaN), nesting
    beyond 32 levels cut: whatever reached a summary, it stays writable."""
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if depth > 32:
        return None
    if isinstance(data, dict):
        return {str(k): finite(v, depth + 1) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [finite(v, depth + 1) for v in data]
    return data


def write_json_atomic(path: Path, data: Any, *, durable: bool = False) -> None:
    """Write ``data`` as JSON through a temporary file renamed over ``path``: a reader (or a
    crash) sees the old file or the new one, never half of one; no ``.tmp`` is left behind.
    ``durable``: the new file is on disk (fsynced, and its directory) before this returns,
    so that even a machine that loses power keeps the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2, sort_keys=False, allow_nan=False)
            f.write("\n")
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
        if durable:
            fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """A numeric CSV of a run directory (metrics, trajectory) as columns; empty cells read as
    NaN. Only a regular file is read (:func:`open_regular`: a FIFO would block for ever). A
    last line without its newline (a run killed while writing it) is left out: what a dead
    run recorded is read up to its last whole line."""
    with os.fdopen(open_regular(path), "r") as f:
        text = f.read()
    text = text[:text.rfind("\n") + 1]
    header = text.partition("\n")[0].strip().split(",")
    if text.count("\n") <= 1:
        return {h: np.empty(0) for h in header}
    data = np.genfromtxt(io.StringIO(text), delimiter=",", skip_header=1, ndmin=2)
    return {h: data[:, i] for i, h in enumerate(header)}


class RunRecorder:
    def __init__(self, out: Path, scenario: Mapping[str, Any], *, summary_every: int = 50,
                 resume: Mapping[str, int] | None = None) -> None:
        """``resume``: continue a run directory from a checkpoint: each file in
        :data:`RECORDED` is cut to the byte offset given (what was written after the
        checkpoint's tick goes; it will be written again) and appended to."""
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        # long-lived on purpose: closed by close() / the context manager
        if resume is None:
            write_json_atomic(self.out / "scenario.json", dict(scenario))
            self._metrics: IO[str] = open(self.out / "metrics.csv", "w")  # noqa: SIM115
            self._traj: IO[str] = open(self.out / "trajectory.csv", "w")  # noqa: SIM115
            self._events: IO[str] = open(self.out / "events.jsonl", "w")  # noqa: SIM115
            self._metrics.write(METRICS_HEADER)
            self._traj.write(TRAJ_HEADER)
        else:  # cut back and appended to through the file itself: never through a link out of the directory
            self._metrics, self._traj, self._events = self._reopen(resume)
        self.summary_every = summary_every
        self._closed = False

    def _reopen(self, resume: Mapping[str, int]) -> list[IO[str]]:
        """The recorded files opened (each must be a regular file of the directory, none a
        link), then each cut to its offset: a refusal cuts nothing."""
        fds: list[int] = []
        try:
            for name in RECORDED:
                try:
                    fds.append(open_regular(self.out / name, os.O_WRONLY | os.O_APPEND, links=False))
                except OSError as exc:  # swapped since the checkpoint was read (the rebuild takes a while)
                    raise ConfigError(f"offsets.{name}", f"{self.out / name}: {exc.strerror}") from None
                if os.fstat(fds[-1]).st_size < resume[name]:
                    raise ConfigError(f"offsets.{name}", f"{self.out / name} is shorter than when the checkpoint "
                                                         "was read")
            for name, fd in zip(RECORDED, fds, strict=True):
                os.ftruncate(fd, resume[name])
        except BaseException:
            for fd in fds:
                os.close(fd)
            raise
        return [os.fdopen(fd, "a") for fd in fds]

    def sync(self) -> dict[str, int]:
        """Everything written so far on disk (flushed and fsynced): the byte offset of each
        file in :data:`RECORDED`, as a checkpoint records them."""
        out = {}
        for name, f in zip(RECORDED, (self._metrics, self._traj, self._events), strict=True):
            f.flush()
            os.fsync(f.fileno())
            out[name] = f.tell()
        return out

    def event(self, tick: int, t: float, kind: str, **fields: Any) -> None:
        rec = {"tick": tick, "t": round(t, 6), "event": kind, **fields}
        self._events.write(json.dumps(rec, sort_keys=False) + "\n")

    def tick(self, m: TickMetrics, x: np.ndarray, y: np.ndarray, phi: np.ndarray, w: np.ndarray,
             alive: np.ndarray, targets: np.ndarray) -> None:
        self._metrics.write(f"{m.tick},{m.t!r},{m.coverage!r},{m.instantaneous!r},{m.alive},"
                            f"{_num(m.min_separation)},{m.out_of_area}\n")
        rows = []
        xs, ys, ps, ws, al, tg = x.tolist(), y.tolist(), phi.tolist(), w.tolist(), alive.tolist(), targets.tolist()
        for i in range(len(xs)):
            rows.append(f"{m.tick},{m.t!r},{i},{xs[i]!r},{ys[i]!r},{ps[i]!r},{ws[i]!r},{int(al[i])},"
                        f"{_num(tg[i][0])},{_num(tg[i][1])}\n")
        self._traj.write("".join(rows))
        # one flush per file per tick: a run that dies keeps every complete tick
        self._metrics.flush()
        self._traj.flush()
        self._events.flush()

    def summary(self, data: Mapping[str, Any]) -> None:
        write_json_atomic(self.out / "summary.json", finite(dict(data)))

    def maps(self, truth: GroundTruth, agent_maps: Mapping[int, np.ndarray]) -> None:
        g = truth.grid
        arrays: dict[str, Any] = {f"uav{i}": m.reshape(g.ny, g.nx) for i, m in agent_maps.items()}
        arrays["covered"] = truth.covered.reshape(g.ny, g.nx)
        arrays["coverable"] = truth.coverable.reshape(g.ny, g.nx)
        np.savez_compressed(self.out / "maps.npz", **arrays)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for f in (self._metrics, self._traj, self._events):
            f.close()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
