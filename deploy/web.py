"""``antiflock monitor --web``: a live web view of a run, served on localhost.

The page (``deploy/web/index.html``) draws the mission area, obstacles, each UAV with its
sensor and radio circles, the ground-truth coverage map and the coverage curve. It gets
everything from one Server-Sent-Events stream, ``/api/stream``, which this server fills
either from the run's Zenoh telemetry (live) or from a finished run directory (replay).
Stdlib HTTP server in threads; the Zenoh callback only puts on a queue.
"""

from __future__ import annotations

import base64
import contextlib
import ipaddress
import json
import logging
import queue
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from antiflock_agents.bus import open_session
from antiflock_agents.errors import ConfigError, ProtocolError
from antiflock_agents.keys import RunKeys, any_run, run_of
from antiflock_agents.mission import finite_number
from antiflock_agents.rejections import Rejections
from antiflock_agents.wire import decode_json

__all__ = ["WebMonitor"]

log = logging.getLogger("antiflock.web")

PAGE = Path(__file__).with_name("web") / "index.html"
MAX_CLIENTS = 32  # browsers on the stream at once; more get 503
REQUEST_TIMEOUT_S = 10.0  # a connection that sends nothing (or reads nothing) for this long is closed
MAX_UAVS_SHOWN = 100_000


def sample_problem(kind: str, data: Any) -> str | None:
    """Why a telemetry sample of ``kind`` is not one the world publishes (None: it is). Anyone
    on the router may publish on the telemetry keys; the page draws what passes."""
    if not isinstance(data, dict):
        return f"{kind}: not a JSON object"
    if kind == "swarm":
        if type(data.get("tick")) is not int or not all(map(finite_number, (data.get("t"), data.get("coverage")))):
            return "swarm: tick, t or coverage missing or not a number"
        uavs = data.get("uavs")
        if not isinstance(uavs, list) or len(uavs) > MAX_UAVS_SHOWN or not all(
                isinstance(u, dict) and type(u.get("id")) is int
                and all(map(finite_number, (u.get("x"), u.get("y"), u.get("phi")))) for u in uavs):
            return "swarm: uavs not a list of poses"
    elif kind == "coverage":
        nx, ny, cells = data.get("nx"), data.get("ny"), data.get("covered")
        if type(nx) is not int or type(ny) is not int or not (0 < nx <= 10_000 and 0 < ny <= 10_000
                                                              and nx * ny <= 10_000_000):
            return "coverage: nx, ny not a grid"
        if not isinstance(cells, str) or len(cells) != 4 * (((nx * ny + 7) // 8 + 2) // 3):
            return "coverage: covered not the grid's bits"
    elif kind == "event" and (not isinstance(data.get("event"), str) or type(data.get("tick")) is not int):
        return "event: event or tick missing"
    return None


def loopback_host(header: str | None) -> bool:
    """Whether an HTTP ``Host`` header names this machine's loopback (``localhost``, a name
    under ``.localhost``, ``127.x.y.z``, ``[::1]``, any port). No header at all (an HTTP/1.0
    client) passes: a browser, which a rebinding page would use, always sends one."""
    if header is None:
        return True
    h = header.strip().lower()
    name = h[1:h.index("]")] if h.startswith("[") and "]" in h else h.rpartition(":")[0] if ":" in h else h
    name = name.removesuffix(".")
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return False
    mapped = ip.ipv4_mapped if isinstance(ip, ipaddress.IPv6Address) else None
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def _offer(inbox: queue.Queue[Any], item: Any) -> None:
    """From a Zenoh thread: queue ``item`` unless the queue is full (then it is dropped)."""
    with contextlib.suppress(queue.Full):
        inbox.put_nowait(item)


class _Hub:
    """Fans messages out to every connected browser; keeps the latest of each kind for late joiners."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.clients: list[queue.Queue[str | None]] = []
        self.latest: dict[str, str] = {}
        self.events: list[str] = []
        self.history: list[list[float]] = []  # (t, coverage), for the curve of late joiners

    def publish(self, kind: str, data: Any) -> None:
        msg = json.dumps({"type": kind, "data": data})
        with self.lock:
            if kind == "swarm":
                self.history.append([data["t"], data["coverage"]])
                if len(self.history) > 4000:
                    self.history = self.history[::2]
            if kind == "event":
                self.events = [*self.events, msg][-50:]
            else:
                self.latest[kind] = msg
            for q in self.clients:
                if q.qsize() < 1000:  # a stalled browser loses frames, never blocks the rest
                    q.put(msg)

    def join(self, most: int) -> queue.Queue[str | None] | None:
        """A new viewer's queue, primed with what a late joiner needs; None when ``most``
        viewers are on already."""
        q: queue.Queue[str | None] = queue.Queue()
        with self.lock:
            if len(self.clients) >= most:
                return None
            q.put(json.dumps({"type": "history", "data": self.history}))
            for kind in ("scenario", "coverage", "swarm", "end"):
                if kind in self.latest:
                    q.put(self.latest[kind])
            for e in self.events:
                q.put(e)
            self.clients.append(q)
        return q

    def leave(self, q: queue.Queue[str | None]) -> None:
        with self.lock:
            if q in self.clients:
                self.clients.remove(q)


class WebMonitor:
    def __init__(self, port: int, *, conf: zenoh.Config | None = None, run: str | None = None,
                 replay: Path | None = None, host: str = "127.0.0.1") -> None:
        self.hub = _Hub()
        self.run, self.replay = run, replay
        self.stop = threading.Event()
        self.rejected = Rejections(log, who="web monitor: ")
        self.frames = self._load_replay(replay) if replay is not None else None  # a bad run directory: one line
        hub, stop = self.hub, self.stop
        try:
            local = ipaddress.ip_address(host).is_loopback
        except ValueError:
            local = host == "localhost"

        class Handler(BaseHTTPRequestHandler):
            timeout = REQUEST_TIMEOUT_S  # a silent connection does not hold its thread for ever

            def log_message(self, *args: Any) -> None:  # quiet
                pass

            def do_GET(self) -> None:
                path = self.path.partition("?")[0]
                # served on a loopback address, it answers only requests addressed to one: a
                # page elsewhere that points its own name at 127.0.0.1 gets 421, not the run
                if local and not loopback_host(self.headers.get("Host")):
                    self.send_error(421, "Misdirected Request")
                    return
                if path in ("/", "/index.html"):
                    body = PAGE.read_bytes()
                    self.send_response(200)
                    self.send_header("Content-Type", "text/html; charset=utf-8")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                elif path == "/api/stream":
                    q = hub.join(MAX_CLIENTS)
                    if q is None:
                        self.send_error(503, "Too many viewers")
                        return
                    try:
                        self.send_response(200)
                        self.send_header("Content-Type", "text/event-stream")
                        self.send_header("Cache-Control", "no-cache")
                        self.end_headers()
                        while not stop.is_set():
                            try:
                                msg = q.get(timeout=0.5)
                            except queue.Empty:
                                self.wfile.write(b": keep-alive\n\n")
                                self.wfile.flush()
                                continue
                            if msg is None:
                                break
                            self.wfile.write(f"data: {msg}\n\n".encode())
                            self.wfile.flush()
                    except OSError:  # gone, or not reading for REQUEST_TIMEOUT_S: its thread ends
                        pass
                    finally:
                        hub.leave(q)
                else:
                    self.send_error(404)

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.session = open_session(conf) if conf is not None and replay is None else None
        self._decl: list[Any] = []

    # -- sources -----------------------------------------------------------------------

    def _live(self) -> None:
        assert self.session is not None
        inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=4096)  # bounded: a flood is dropped
        every = any_run(self.run)
        self._decl.append(self.session.declare_subscriber(
            every.telemetry_all, lambda s: _offer(inbox, (str(s.key_expr), s.payload.to_bytes()))))
        self._decl.append(self.session.liveliness().declare_subscriber(
            every.all_worlds_alive,
            lambda s: _offer(inbox, (str(s.key_expr), b"" if s.kind == zenoh.SampleKind.DELETE else b"+")),
            history=True))
        while not self.stop.is_set():
            try:
                key, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            key_run = run_of(key)
            p = RunKeys(key_run).parse(key) if key_run else None
            if p is None:
                continue  # not a key of antiflock's schema
            if self.run is None:
                self.run = key_run
            if key_run != self.run:
                continue
            if p.kind == "alive_world":
                if payload == b"":
                    self.hub.publish("end", {})
                continue
            kind = {"events": "event"}.get(p.kind.removeprefix("telemetry_"), p.kind.removeprefix("telemetry_"))
            if kind not in ("swarm", "coverage", "scenario", "event"):
                continue
            try:
                data = decode_json(payload, "telemetry", 4 * 1024 * 1024)
            except ProtocolError as exc:
                self.rejected.add(exc.reason)
                continue
            why = sample_problem(kind, data)
            if why is not None:  # counted and left out: the page shows what the world publishes
                self.rejected.add(why)
                continue
            self.hub.publish(kind, data)

    @staticmethod
    def _load_replay(d: Path) -> list[tuple[str, Any]]:
        """Every message of a replay of the finished run in ``d``, read and checked before
        anything is served: a missing, damaged or foreign file is one ConfigError naming it
        (as ``antiflock monitor RUN_DIR`` reads it); event lines that are not a run's are
        left out; non-finite numbers go as null (JSON has no NaN)."""
        from sim_world.recording import finite

        from .monitor import _run_json, run_events, run_tables

        scen = _run_json(d / "scenario.json")
        if not isinstance(scen, dict):
            raise ConfigError(str(d / "scenario.json"), "not a JSON object")
        m, tr = run_tables(d)
        events = [e for e in run_events(d, last=False) if sample_problem("event", e) is None]
        path = d / "maps.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                cov = z["covered"]
                if cov.ndim != 2 or cov.size > 10_000_000:
                    raise ValueError("covered: not a grid")
                ny, nx = cov.shape
                covered = cov.astype(bool).ravel()
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise ConfigError(str(path), f"cannot read: {str(exc)[:80]}") from None
        frames: list[tuple[str, Any]] = [("scenario", finite(scen) | {"run_id": d.name})]
        ticks = m["tick"].astype(int)
        step = max(1, len(ticks) // 300)  # about 300 frames
        ev_i = 0
        for idx in range(0, len(ticks), step):
            k = ticks[idx]
            sel = tr["tick"] == k
            uavs = [{"id": int(i), "x": float(x), "y": float(y), "phi": float(ph), "w": float(w),
                     "status": "active" if al else "failed"}
                    for i, x, y, ph, w, al in zip(tr["uav"][sel], tr["x"][sel], tr["y"][sel], tr["phi"][sel],
                                                  tr["w"][sel], tr["alive"][sel], strict=True)]
            frames.append(("swarm", finite({"tick": int(k), "t": float(m["t"][idx]),
                                            "coverage": float(m["coverage"][idx]),
                                            "instantaneous": float(m["instantaneous"][idx]),
                                            "alive": int(m["alive"][idx]), "uavs": uavs})))
            while ev_i < len(events) and events[ev_i]["tick"] <= k:
                frames.append(("event", finite(events[ev_i])))
                ev_i += 1
        frames.append(("coverage", {"tick": int(ticks[-1]), "nx": nx, "ny": ny,
                                    "covered": base64.b64encode(np.packbits(covered).tobytes()).decode()}))
        frames.append(("end", {}))
        return frames

    def _replay(self, speed_ticks_per_s: float = 200.0) -> None:
        assert self.frames is not None
        swarms = sum(1 for kind, _ in self.frames if kind == "swarm")
        ticks = [data["tick"] for kind, data in self.frames if kind == "swarm"]
        step = max(1, (ticks[-1] - ticks[0]) // max(swarms - 1, 1)) if len(ticks) > 1 else 1
        for kind, data in self.frames:
            if self.stop.is_set():
                return
            self.hub.publish(kind, data)
            if kind == "swarm":
                time.sleep(step / speed_ticks_per_s)

    def serve_forever(self) -> None:
        src = threading.Thread(target=self._replay if self.replay else self._live, daemon=True)
        src.start()
        try:
            self.httpd.serve_forever(poll_interval=0.2)
        finally:
            self.close()

    def close(self) -> None:
        self.stop.set()
        for d in self._decl:
            d.undeclare()
        self._decl.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.httpd.server_close()
