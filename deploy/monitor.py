"""``antiflock monitor``: a live terminal view of a running swarm, from its Zenoh telemetry.

It is a plain Zenoh client: it subscribes to ``antiflock/<run>/telemetry/**`` and watches
the run's liveliness tokens, exactly as any third-party monitor could (docs/protocol.md).
Without a run id it follows the first run whose world it sees. It redraws in place a few
times a second and exits on Ctrl-C, when the world's token vanishes (the run ended), or
after ``frames`` redraws. Given a run directory instead, it shows the finished run.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import zenoh

from antiflock_agents.bus import open_session
from antiflock_agents.errors import ConfigError, ProtocolError
from antiflock_agents.keys import RunKeys, any_run, run_of
from antiflock_agents.mission import finite_number
from antiflock_agents.wire import decode_json

__all__ = ["monitor_live", "render", "show_finished"]


def _offer(inbox: queue.Queue[Any], item: Any) -> None:
    """From a Zenoh thread: queue ``item`` unless the queue is full (then it is dropped)."""
    with contextlib.suppress(queue.Full):
        inbox.put_nowait(item)


def _bar(frac: float, width: int = 30) -> str:
    n = round(width * max(0.0, min(1.0, frac)))
    return "█" * n + "·" * (width - n)


def render(run: str, swarm: dict[str, Any] | None, agents: dict[int, dict[str, Any]], events: deque[dict[str, Any]],
           alive: set[str], ended: bool = False) -> str:
    """One frame as text (pure: the tests call it)."""
    lines = [f"antiflock monitor — run {run}{'  (ended)' if ended else ''}"]
    if swarm is None:
        lines.append("waiting for telemetry…")
        return "\n".join(lines)
    cov, inst = swarm["coverage"], swarm["instantaneous"]
    lines.append(f"tick {swarm['tick']}  t = {swarm['t']:.1f} s  live UAVs {swarm['alive']}  "
                 f"processes alive {len(alive)}")
    lines.append(f"coverage {_bar(cov)} {100 * cov:6.2f} %   instantaneous {100 * inst:5.2f} %")
    r = swarm.get("radio", {})
    lines.append(f"radio: {r.get('sent', 0)} sent, {r.get('delivered', 0)} delivered, {r.get('dropped', 0)} dropped")
    lines.append("")
    lines.append(f"{'UAV':>4} {'x (m)':>8} {'y (m)':>8} {'head°':>6} {'w':>7} {'status':<12} {'neighbours':<14} "
                 f"{'map':>6}")
    for u in swarm["uavs"]:
        a = agents.get(u["id"], {})
        nb = ",".join(map(str, a.get("neighbours", []))) or "-"
        known = f"{100 * a['known']:.0f}%" if "known" in a else "?"
        lines.append(f"{u['id']:>4} {u['x']:8.1f} {u['y']:8.1f} {math.degrees(u['phi']):6.0f} {u['w']:7.3f} "
                     f"{u['status']:<12} {nb:<14} {known:>6}")
    lines.append("")
    lines.append("recent events:")
    for e in list(events)[-8:]:
        extra = {k: v for k, v in e.items() if k not in ("tick", "t", "event")}
        lines.append(f"  t={e['t']:7.1f} s  {e['event']:<22} {json.dumps(extra) if extra else ''}")
    return "\n".join(lines)


def monitor_live(conf: zenoh.Config, run: str | None, *, frames: int | None = None, plain: bool = False,
                 out: TextIO = sys.stdout, refresh_s: float = 0.25, wait_s: float = 30.0) -> int:
    """Follow a run until it ends (0), Ctrl-C (0) or no run is seen within ``wait_s`` (1)."""
    inbox: queue.Queue[tuple[str, str, bytes | bool]] = queue.Queue(maxsize=4096)  # bounded: a flood is dropped
    session = open_session(conf)
    decl: list[Any] = []
    stop = {"now": False}
    old = signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))

    def on_tel(s: zenoh.Sample) -> None:
        _offer(inbox, ("tel", str(s.key_expr), s.payload.to_bytes()))

    def on_alive(s: zenoh.Sample) -> None:
        _offer(inbox, ("alive", str(s.key_expr), s.kind != zenoh.SampleKind.DELETE))

    try:
        every = any_run(run)
        decl.append(session.liveliness().declare_subscriber(every.all_alive, on_alive, history=True))
        decl.append(session.declare_subscriber(every.telemetry_all, on_tel))
        swarm: dict[str, Any] | None = None
        agents: dict[int, dict[str, Any]] = {}
        events: deque[dict[str, Any]] = deque(maxlen=50)
        alive: set[str] = set()
        ended, seen_world, drawn = False, False, 0
        deadline = time.monotonic() + wait_s
        while not stop["now"]:
            next_draw = time.monotonic() + refresh_s
            while (left := next_draw - time.monotonic()) > 0:
                try:
                    kind, key, val = inbox.get(timeout=left)
                except queue.Empty:
                    break
                key_run = run_of(key)
                p = RunKeys(key_run).parse(key) if key_run else None
                if p is None:
                    continue  # not a key of antiflock's schema
                if run is None and p.kind == "alive_world" and val:
                    run = key_run  # follow the first run whose world appears
                if run is None or key_run != run:
                    continue
                if kind == "alive":
                    if val:
                        alive.add(key)
                    else:
                        alive.discard(key)
                    if p.kind == "alive_world":
                        seen_world = seen_world or bool(val)
                        ended = ended or (seen_world and not val)
                    continue
                try:
                    data = decode_json(val, "telemetry", 4 * 1024 * 1024)  # type: ignore[arg-type]
                except ProtocolError:
                    continue
                if p.kind == "telemetry_swarm" and isinstance(data, dict):
                    swarm = data
                elif p.kind == "telemetry_agent" and isinstance(data, dict) and p.uav is not None:
                    agents[p.uav] = data
                elif p.kind == "telemetry_events" and isinstance(data, dict):
                    events.append(data)
            if run is None:
                if time.monotonic() > deadline:
                    print("antiflock monitor: no run seen", file=sys.stderr)
                    return 1
                continue
            try:
                frame = render(run, swarm, agents, events, alive, ended)
            except (KeyError, TypeError, ValueError, AttributeError):  # telemetry of the wrong shape
                swarm, agents = None, {}
                events.clear()
                frame = render(run, None, {}, events, alive, ended) + "\n(malformed telemetry ignored)"
            out.write(frame + "\n\n" if plain else "\x1b[H\x1b[2J" + frame + "\n")
            out.flush()
            drawn += 1
            if ended or (frames is not None and drawn >= frames):
                break
        return 0
    finally:
        signal.signal(signal.SIGINT, old)
        for d in decl:
            d.undeclare()
        session.close()


#: the largest file of a run directory the monitor reads whole (summary, events)
MAX_RUN_FILE = 256 * 1024 * 1024


def _run_json(path: Path) -> Any:
    from sim_world.recording import read_regular

    try:
        data = read_regular(path, MAX_RUN_FILE)  # one byte more than decode_json takes: an oversized file says so
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read: {exc.strerror}") from None
    try:
        return decode_json(data, path.name, MAX_RUN_FILE)
    except ProtocolError as exc:
        raise ConfigError(str(path), exc.reason) from None


def run_tables(run_dir: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A run directory's metrics and trajectory tables, checked: a file that is missing,
    damaged or not a run's table is one :class:`ConfigError` naming it."""
    from sim_world.recording import read_csv

    cols: dict[str, dict[str, Any]] = {}
    for name, need in (("trajectory.csv", ("tick", "uav", "x", "y", "phi", "w", "alive")),
                       ("metrics.csv", ("tick", "t", "coverage", "instantaneous", "alive"))):
        path = run_dir / name
        try:
            c = read_csv(path)
        except (OSError, ValueError, UnicodeDecodeError) as exc:  # numpy's message spans lines: one line
            raise ConfigError(str(path), f"cannot read: {' '.join(str(exc).split())[:100]}") from None
        missing = [k for k in need if k not in c]
        if missing:
            raise ConfigError(str(path), f"not a run's table (no column {missing[0]!r:.40})")
        whole = ("tick", "uav") if name == "trajectory.csv" else ("tick", "alive")  # read as integers
        if not len(c["tick"]) or not all(np.isfinite(c[k]).all() and (np.abs(c[k]) < 2**53).all() for k in whole):
            raise ConfigError(str(path), "not a run's table (no rows, or a tick, UAV or count that is no integer)")
        cols[name] = c
    return cols["metrics.csv"], cols["trajectory.csv"]


def run_events(run_dir: Path, *, last: bool) -> list[dict[str, Any]]:
    """The events of a run directory's ``events.jsonl`` that are a run's (an object naming its
    event, at a finite time), from at most :data:`MAX_RUN_FILE` bytes of it — the last ones
    (``last``) or the first; a missing or unreadable file has none."""
    from sim_world.recording import open_regular

    try:
        with os.fdopen(open_regular(run_dir / "events.jsonl"), "rb") as f:
            if last:
                f.seek(max(0, f.seek(0, 2) - MAX_RUN_FILE))
            lines = f.read(MAX_RUN_FILE).splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            e = decode_json(line, "event", MAX_RUN_FILE)
        except ProtocolError:
            continue
        if isinstance(e, dict) and isinstance(e.get("event"), str) and finite_number(e.get("t")):
            out.append(e)
    return out


def show_finished(run_dir: Path, out: TextIO = sys.stdout) -> int:
    """The last state of a finished (or dead) run, from its directory. A file that is
    missing, damaged or not what a run writes is one :class:`ConfigError` naming it; an
    event line or an agent entry that is not one is left out."""
    s = _run_json(run_dir / "summary.json")
    if not isinstance(s, dict):
        raise ConfigError(str(run_dir / "summary.json"), "not a JSON object")
    m, tr = run_tables(run_dir)
    last = tr["tick"] == tr["tick"].max()
    uavs = [{"id": int(i), "x": float(x), "y": float(y), "phi": float(p), "w": float(w),
             "status": "active" if al else "failed"}
            for i, x, y, p, w, al in zip(tr["uav"][last], tr["x"][last], tr["y"][last], tr["phi"][last],
                                         tr["w"][last], tr["alive"][last], strict=True)]
    radio = {k: v if finite_number(v) else 0 for k, v in (("sent", s.get("messages_sent", 0)),
                                                          ("delivered", s.get("messages_delivered", 0)),
                                                          ("dropped", s.get("messages_dropped", 0)))}
    swarm = {"tick": int(m["tick"][-1]), "t": float(m["t"][-1]), "coverage": float(m["coverage"][-1]),
             "instantaneous": float(m["instantaneous"][-1]), "alive": int(m["alive"][-1]), "uavs": uavs,
             "radio": radio}
    agents: dict[int, dict[str, Any]] = {}
    raw_agents = s.get("agents", {})
    for k, v in (raw_agents.items() if isinstance(raw_agents, dict) else ()):
        if not (isinstance(k, str) and k.isdigit() and len(k) <= 6 and isinstance(v, dict)):
            continue
        a: dict[str, Any] = {}
        if finite_number(v.get("known")):
            a["known"] = v["known"]
        nb = v.get("neighbours")
        if isinstance(nb, list) and all(type(j) is int for j in nb):
            a["neighbours"] = nb[:64]
        agents[int(k)] = a
    events: deque[dict[str, Any]] = deque(run_events(run_dir, last=True), maxlen=8)
    out.write(render(str(run_dir), swarm, agents, events, set(), ended=True) + "\n")
    return 0
