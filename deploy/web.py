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
import json
import queue
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from antiflock_agents.bus import open_session
from antiflock_agents.errors import ProtocolError
from antiflock_agents.keys import RunKeys, any_run, run_of
from antiflock_agents.wire import decode_json

__all__ = ["WebMonitor"]

PAGE = Path(__file__).with_name("web") / "index.html"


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

    def join(self) -> queue.Queue[str | None]:
        q: queue.Queue[str | None] = queue.Queue()
        with self.lock:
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
        hub, stop = self.hub, self.stop

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:  # quiet
                pass

            def do_GET(self) -> None:
                path = self.path.partition("?")[0]
                if path in ("/", "/index.html"):
                    body = PAGE.read_bytes()
                    self.send_response(200)
                    self.send_header("Content-Type", "text/html; charset=utf-8")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                elif path == "/api/stream":
                    self.send_response(200)
                    self.send_header("Content-Type", "text/event-stream")
                    self.send_header("Cache-Control", "no-cache")
                    self.end_headers()
                    q = hub.join()
                    try:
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
                    except (BrokenPipeError, ConnectionResetError):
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
            kind = p.kind.removeprefix("telemetry_")
            try:
                data = decode_json(payload, "telemetry", 4 * 1024 * 1024)
            except ProtocolError:
                continue
            if kind == "swarm":
                self.hub.publish("swarm", data)
            elif kind == "coverage":
                self.hub.publish("coverage", data)
            elif kind == "scenario":
                self.hub.publish("scenario", data)
            elif kind == "events":
                self.hub.publish("event", data)

    def _replay(self, speed_ticks_per_s: float = 200.0) -> None:
        from .plots import read_csv

        d = self.replay
        assert d is not None
        scen = json.loads((d / "scenario.json").read_text())
        self.hub.publish("scenario", scen | {"run_id": d.name})
        m = read_csv(d / "metrics.csv")
        tr = read_csv(d / "trajectory.csv")
        events = [json.loads(x) for x in (d / "events.jsonl").read_text().splitlines()]
        with np.load(d / "maps.npz") as z:
            ny, nx = z["covered"].shape
            covered = z["covered"].ravel()
        ticks = m["tick"].astype(int)
        step = max(1, len(ticks) // 300)  # about 300 frames
        ev_i = 0
        for idx in range(0, len(ticks), step):
            if self.stop.is_set():
                return
            k = ticks[idx]
            sel = tr["tick"] == k
            uavs = [{"id": int(i), "x": float(x), "y": float(y), "phi": float(ph), "w": float(w),
                     "status": "active" if al else "failed"}
                    for i, x, y, ph, w, al in zip(tr["uav"][sel], tr["x"][sel], tr["y"][sel], tr["phi"][sel],
                                                  tr["w"][sel], tr["alive"][sel], strict=True)]
            self.hub.publish("swarm", {"tick": int(k), "t": float(m["t"][idx]), "coverage": float(m["coverage"][idx]),
                                       "instantaneous": float(m["instantaneous"][idx]), "alive": int(m["alive"][idx]),
                                       "uavs": uavs})
            while ev_i < len(events) and events[ev_i]["tick"] <= k:
                self.hub.publish("event", events[ev_i])
                ev_i += 1
            time.sleep(step / speed_ticks_per_s)
        self.hub.publish("coverage", {"tick": int(ticks[-1]), "nx": nx, "ny": ny,
                                      "covered": base64.b64encode(np.packbits(covered).tobytes()).decode()})
        self.hub.publish("end", {})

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
