"""Checkpoints of a lockstep run, and rebuilding the state one names.

A lockstep run is a pure function of its scenario and seed for as long as nothing the
scenario did not script has happened (no unscripted loss, no missed deadline, no incident):
the engines are bit-identical. So a checkpoint does not copy the world's arrays, the radio's
queues, every agent's map and every generator's state; it names what is needed to *rebuild*
them and to check the rebuild:

- ``tick`` K: the recording is complete up to and including tick K;
- ``offsets``: the byte length of each file the run appends to (:data:`RECORDED`) at K;
- ``digest``: a SHA-256 of the world's state at the end of tick K (poses, commands,
  liveness, cells known per agent, the covered cells, the radio's generator state).

Resuming flies ticks 0 … K in one process (:meth:`InprocEngine.advance`), checks the
digest, cuts the files back to the offsets and continues from K + 1 with new agent
processes, each of which rebuilds its own core the same way (``agent --resume-at K``); the
world checks every agent's first answer against its own rebuilt copy of that agent.

The world writes a checkpoint only at a *quiet* tick: every UAV of the scenario flying and
answering, none frozen, failed, being killed or replaced, no spawned UAV, and nothing so far
that made the run differ from its seed. A run past such a point (a scripted kill, say) keeps
its last checkpoint from before it. Each write is atomic and durable (a temporary file,
fsynced, renamed over the old one): a kill during a checkpoint leaves the previous one.

Rebuilding costs what flying ticks 0 … K in one process costs (docs/benchmarks.md), once in
the world and once in every agent process.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from antiflock_agents.errors import ConfigError
from antiflock_agents.keys import valid_run_id
from antiflock_agents.mission import MissionSpec

from .recording import METRICS_HEADER, RECORDED, TRAJ_HEADER, open_regular, read_regular, write_json_atomic

if TYPE_CHECKING:
    from antiflock_agents.core import AgentCore

    from .engine import InprocEngine
    from .world import WorldSim

__all__ = ["CHECKPOINT", "Checkpoint", "read_checkpoint", "rebuild", "rebuild_core", "state_digest",
           "write_checkpoint"]

CHECKPOINT = "checkpoint.json"
SCHEMA = 1
MAX_BYTES = 64 * 1024
_DIGEST = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True, slots=True)
class Checkpoint:
    run_id: str
    tick: int
    offsets: dict[str, int]
    digest: str

    def to_dict(self) -> dict[str, Any]:
        return {"schema": SCHEMA, "run_id": self.run_id, "tick": self.tick, "offsets": dict(self.offsets),
                "digest": self.digest}


def state_digest(sim: WorldSim) -> str:
    """SHA-256 of the world's state at the end of a tick (what the next tick starts from)."""
    h = hashlib.sha256()
    for a in (sim.x, sim.y, sim.phi, sim.w, sim.alive, sim.failed, sim.targets, sim.known, sim.truth.covered):
        arr = np.ascontiguousarray(a)
        h.update(str((arr.dtype.str, arr.shape)).encode())
        h.update(arr.tobytes())
    h.update(json.dumps(sim.radio.rng.bit_generator.state, sort_keys=True, default=str).encode())
    h.update(str(sim.ticks).encode())
    return h.hexdigest()


def write_checkpoint(out: Path, cp: Checkpoint) -> None:
    write_json_atomic(Path(out) / CHECKPOINT, cp.to_dict(), durable=True)


def read_checkpoint(run_dir: Path | str) -> Checkpoint:
    """The run directory's checkpoint, checked field by field against the files it names
    (a hostile or damaged file is one ``ConfigError`` naming the field)."""
    path = Path(run_dir) / CHECKPOINT
    where = str(path)
    try:
        raw = read_regular(path, MAX_BYTES, links=False)
    except FileNotFoundError:
        raise ConfigError(where, "no checkpoint (the run wrote none: it is not a lockstep run of this version, "
                                 "or it never reached a quiet tick; docs/reliability.md)") from None
    except OSError as exc:
        raise ConfigError(where, f"cannot be read: {exc.strerror}") from None
    if len(raw) > MAX_BYTES:
        raise ConfigError(where, f"larger than a checkpoint can be ({MAX_BYTES} bytes)")
    try:
        data = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise ConfigError(where, f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(data, dict):
        raise ConfigError(where, "must be a JSON object")
    expected = {"schema", "run_id", "tick", "offsets", "digest"}
    if set(data) != expected:
        odd = sorted(set(data) ^ expected)
        raise ConfigError(f"{where}: {odd[0][:40]}", "unknown key" if odd[0] in data else "missing")
    if data["schema"] != SCHEMA or isinstance(data["schema"], bool):
        raise ConfigError(f"{where}: schema", f"must be {SCHEMA}, got {str(data['schema'])[:20]}")
    run_id = data["run_id"]
    if not valid_run_id(run_id):
        raise ConfigError(f"{where}: run_id", "must be 1–64 letters, digits, '_', '.' or '-'")
    tick = data["tick"]
    if not isinstance(tick, int) or isinstance(tick, bool) or not 0 <= tick < 10**9:
        raise ConfigError(f"{where}: tick", f"must be an integer in [0, 1e9), got {str(tick)[:20]}")
    digest = data["digest"]
    if not isinstance(digest, str) or not _DIGEST.match(digest):
        raise ConfigError(f"{where}: digest", "must be 64 lower-case hex digits")
    offsets = data["offsets"]
    if not isinstance(offsets, dict) or set(offsets) != set(RECORDED):
        raise ConfigError(f"{where}: offsets", f"must name exactly {', '.join(RECORDED)}")
    for name in RECORDED:
        n = offsets[name]
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise ConfigError(f"{where}: offsets.{name}", f"must be a byte offset (integer ≥ 0), got {str(n)[:20]}")
        _check_end(Path(run_dir) / name, n, tick, f"{where}: offsets.{name}")
    return Checkpoint(run_id, tick, dict(offsets), digest)


_HEADERS = {"metrics.csv": METRICS_HEADER.encode(), "trajectory.csv": TRAJ_HEADER.encode()}
_TAIL = 64 * 1024  # far longer than any line a run writes


def _check_end(path: Path, n: int, tick: int, field: str) -> None:
    """The recorded file ``path`` (which resuming cuts to ``n`` bytes and appends to) is a
    regular file of the run directory, and ``n`` ends the record of tick ``tick``: the CSVs'
    last row before it is that tick's, an event before it is of that tick or earlier.
    Otherwise the resumed run's files would lose their headers, hold a torn line or repeat
    ticks."""
    try:
        fd = open_regular(path, links=False)
    except FileNotFoundError:
        raise ConfigError(field, "the file is missing from the run directory") from None
    except OSError as exc:
        raise ConfigError(field, f"{path.name}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as f:
        have = os.fstat(f.fileno()).st_size
        if n > have:
            raise ConfigError(field, f"{n} is past the end of the file ({have} bytes)")
        head = _HEADERS.get(path.name)
        if head is not None and f.read(len(head)) != head:
            raise ConfigError(field, f"{path.name} does not begin with its header")
        start = max(0, n - _TAIL)
        f.seek(start)
        chunk = f.read(n - start)
        after = f.read(_TAIL).split(b"\n", 1)[0]  # the first line the resumed run writes again
    if n and not chunk.endswith(b"\n"):
        raise ConfigError(field, f"{n} does not end a line of {path.name}")
    before = chunk[:-1].rsplit(b"\n", 1)[-1] if n else b""
    if head is not None:
        if n < len(head) or not before.startswith(f"{tick},".encode()):
            raise ConfigError(field, f"the line of {path.name} before byte {n} is not a row of tick {tick}")
        if after and not _tick_of(after, csv=True) > tick:
            raise ConfigError(field, f"the line of {path.name} after byte {n} is of tick {tick} or earlier "
                                     "(the cut would lose it)")
        return
    if before and not 0 <= _tick_of(before, csv=False) <= tick:
        raise ConfigError(field, f"the line of {path.name} before byte {n} is not an event of tick {tick} or earlier")
    if after and not _tick_of(after, csv=False) > tick:
        raise ConfigError(field, f"the line of {path.name} after byte {n} is an event of tick {tick} or earlier "
                                 "(the cut would lose it)")


def _tick_of(line: bytes, *, csv: bool) -> int:
    """The tick a recorded line is of (−1 if it names none)."""
    if csv:
        first = line.split(b",", 1)[0]
        return int(first) if first.isdigit() and len(first) <= 12 else -1
    try:
        event = json.loads(line)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return -1
    at = event.get("tick") if isinstance(event, dict) else None
    return at if type(at) is int and at >= 0 else -1


def rebuild(spec: MissionSpec, cp: Checkpoint, where: str = CHECKPOINT,
            halted: Callable[[], bool] | None = None) -> InprocEngine:
    """The whole run at the end of tick ``cp.tick``, flown in this process and checked
    against the checkpoint's digest."""
    from .engine import InprocEngine

    if cp.tick >= spec.max_ticks:
        raise ConfigError(f"{where}: tick", f"{cp.tick} is the mission's last tick: nothing is left to resume")
    engine = InprocEngine(spec)
    engine.advance(cp.tick, halted)
    if state_digest(engine.sim) != cp.digest:
        raise ConfigError(f"{where}: digest", f"the state rebuilt from the scenario and seed at tick {cp.tick} is "
                                              "not the one recorded (another scenario.json, or another version)")
    return engine


def rebuild_core(spec: MissionSpec, uav: int, tick: int, halted: Callable[[], bool] | None = None) -> AgentCore:
    """One agent's core at the end of tick ``tick``: the whole run flown in this process."""
    from .engine import InprocEngine

    if not 0 <= tick < spec.max_ticks:
        raise ConfigError("--resume-at", f"must be a tick in [0, {spec.max_ticks}), got {tick}")
    engine = InprocEngine(spec)
    engine.advance(tick, halted)
    core = engine.agents.get(uav)
    if core is None or not engine.sim.alive[uav]:
        raise ConfigError("--resume-at", f"UAV {uav} is not flying at tick {tick}")
    return core
