"""The web view, driven by headless Chromium against a live run and a finished one.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: no
port, no websocket): the test loads the page, then awaits, inside the page, the moment
its live stream has delivered what the assertions look at (a ``message`` event of the
page's ``EventSource`` after which a condition on the page holds) — an event, not a hold
or a sleep — and takes the DOM and a screenshot of that state.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import fcntl
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from deploy.launcher import start_router
from deploy.procs import ProcessGroup, free_port

from .zharness import Observer, Run, kill_leftovers

pytestmark = pytest.mark.integration
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

# Chromium reads DevTools commands on its fd 3 and writes answers and events on fd 4: a
# trampoline puts the pipe ends there (no preexec_fn: the test process has Zenoh threads).
_TRAMPOLINE = ("import os, sys; r, w = int(sys.argv[1]), int(sys.argv[2]); os.dup2(r, 3); os.dup2(w, 4); "
               "os.close(r); os.close(w); os.execv(sys.argv[3], sys.argv[3:])")


class _Chromium:
    """Headless Chromium with one page, as an async context manager: on the way out the
    browser is asked to close, then killed with its process group if it does not, and
    reaped; anything still naming its profile directory is killed too."""

    def __init__(self, tmp: Path) -> None:
        if CHROMIUM is None:
            pytest.skip("Chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
        self.profile = tmp / "chromium-profile"
        self.next_id = 0
        self.waiting: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self.events: dict[str, list[asyncio.Future[dict[str, Any]]]] = {}

    async def __aenter__(self) -> _Chromium:
        assert CHROMIUM is not None
        cmd_r, cmd_w = os.pipe()
        res_r, res_w = os.pipe()
        # the child's ends above fd 4, so that moving one onto 3 or 4 cannot clobber the other
        r, w = (fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 5) for fd in (cmd_r, res_w))
        os.close(cmd_r)
        os.close(res_w)
        argv = [sys.executable, "-c", _TRAMPOLINE, str(r), str(w), CHROMIUM, "--headless", "--no-sandbox",
                "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--remote-debugging-pipe",
                f"--user-data-dir={self.profile}", "--window-size=1100,760", "about:blank"]
        try:
            self.proc = subprocess.Popen(argv, pass_fds=(r, w), start_new_session=True, stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        finally:
            os.close(r)
            os.close(w)
        self.cmd = cmd_w
        loop = asyncio.get_running_loop()
        self.reader = asyncio.StreamReader(limit=64 * 1024 * 1024, loop=loop)  # a screenshot is one message
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(self.reader), os.fdopen(res_r, "rb"))
        self.pump = asyncio.create_task(self._pump())
        target = await self.call("Target.createTarget", url="about:blank")
        self.session = (await self.call("Target.attachToTarget", targetId=target["targetId"], flatten=True))[
            "sessionId"]
        await self.call("Page.enable", session=self.session)
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(10):
                    await self.call("Browser.close")
            try:
                await asyncio.wait_for(asyncio.to_thread(self.proc.wait), 10)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                await asyncio.to_thread(self.proc.wait)
        finally:
            if self.proc.poll() is None:  # cancelled above: still kill and reap it
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
            self.pump.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self.pump
            os.close(self.cmd)
            kill_leftovers(str(self.profile))  # a renderer or helper that outlived the browser

    async def _pump(self) -> None:
        """Answers to their calls, events to whoever awaits them; EOF fails everybody."""
        try:
            while True:
                m = json.loads((await self.reader.readuntil(b"\0"))[:-1])
                if "id" in m and m["id"] in self.waiting:
                    fut = self.waiting.pop(m["id"])
                    if not fut.done():
                        fut.set_result(m)
                for fut in self.events.pop(m.get("method", ""), []):
                    if not fut.done():
                        fut.set_result(m)
        except (asyncio.IncompleteReadError, ConnectionError) as exc:
            for fut in [*self.waiting.values(), *(f for fs in self.events.values() for f in fs)]:
                if not fut.done():
                    fut.set_exception(RuntimeError(f"Chromium went away: {exc!r}"))

    def _event(self, method: str) -> asyncio.Future[dict[str, Any]]:
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self.events.setdefault(method, []).append(fut)
        return fut

    async def call(self, method: str, *, session: str | None = None, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self.waiting[self.next_id] = fut
        msg: dict[str, Any] = {"id": self.next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self.cmd, json.dumps(msg).encode() + b"\0")
        answer = await fut
        if "error" in answer:
            raise RuntimeError(f"{method}: {answer['error']}")
        return dict(answer["result"])

    async def load(self, url: str) -> None:
        loaded = self._event("Page.loadEventFired")
        await self.call("Page.navigate", session=self.session, url=url)
        await loaded

    async def when(self, condition: str) -> str:
        """The page's DOM as soon as ``condition`` (JavaScript, on the page's globals) holds:
        checked now and after each message of the page's stream (its own handler runs first),
        then two animation frames later, so that the canvas has been drawn."""
        script = f"""new Promise(resolve => {{
            const ok = () => {{ try {{ return Boolean({condition}); }} catch (e) {{ return false; }} }};
            const done = () => requestAnimationFrame(() => requestAnimationFrame(
                () => resolve(document.documentElement.outerHTML)));
            if (ok()) return done();
            src.addEventListener("message", function seen() {{
                if (ok()) {{ src.removeEventListener("message", seen); done(); }}
            }});
        }})"""
        r = await self.call("Runtime.evaluate", session=self.session, expression=script, awaitPromise=True,
                            returnByValue=True)
        assert "exceptionDetails" not in r, r
        return str(r["result"]["value"])

    async def screenshot(self, path: Path) -> None:
        shot = await self.call("Page.captureScreenshot", session=self.session, format="png")
        path.write_bytes(base64.b64decode(shot["data"]))


def _start_web(pg: ProcessGroup, *args: str) -> str:
    port = free_port()
    web = pg.start(f"web-{port}", [sys.executable, "-m", "deploy.cli", "monitor", "--web", "--port", str(port),
                                   *args], pipe_stdout=True)
    line = web.wait_line(lambda s: s.startswith("READY"), timeout=30)
    return line.split()[1]


@pytest.mark.long
async def test_web_view_shows_a_live_run(tmp_path, pg):
    if CHROMIUM is None:
        pytest.skip("Chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
    spec = MissionSpec(seed=1, duration_s=900.0, stop_coverage=None, obstacles=PAPER_OBSTACLES, deadline_s=5.0)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(130)  # the scenario is republished every 25 ticks: the page gets it
            url = _start_web(pg, run.run_id, "--connect", ep)
            async with _Chromium(tmp_path) as browser:
                await browser.load(url)
                # the page has the scenario of this run, a swarm frame after tick 130 with
                # its table, and a coverage map (the heat map of the screenshot)
                dom = await browser.when(
                    f"scen && scen.run_id === {json.dumps(run.run_id)} && swarm && swarm.tick > 130 && covered "
                    "&& document.querySelectorAll('#uavs tbody tr').length === swarm.uavs.length")
                shot = tmp_path / "live.png"
                await browser.screenshot(shot)
    assert f"antiflock — {run.run_id}" in dom
    m = re.search(r"tick (\d+) · t = [\d.]+ s · coverage ([\d.]+) % · uavs (\d)", dom)
    assert m, dom[:2000]
    assert int(m[1]) > 130 and 0 < float(m[2]) < 100 and m[3] == "5"
    assert dom.count('class="active"') == 5  # the UAV table
    _assert_picture(shot)


async def test_web_view_replays_a_finished_run(tmp_path, pg):
    if CHROMIUM is None:
        pytest.skip("Chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
    from antiflock_agents.mission import Event
    from sim_world.engine import InprocEngine
    InprocEngine(MissionSpec(seed=2, duration_s=60.0, stop_coverage=None, events=(Event(30.0, "kill", uav=1),)),
                 out=tmp_path / "done").run()
    async with asyncio.timeout(120):
        url = _start_web(pg, str(tmp_path / "done"))
        async with _Chromium(tmp_path) as browser:
            await browser.load(url)
            # the replay's last message is "end" (after the final frame and the coverage map)
            dom = await browser.when("document.getElementById('status').textContent.endsWith(' · ended')")
            shot = tmp_path / "replay.png"
            await browser.screenshot(shot)
    assert "antiflock — done" in dom and "ended" in dom
    assert "tick 300" in dom and "uavs 4" in dom and 'class="failed"' in dom and "uav_failed" in dom
    _assert_picture(shot)


def _assert_picture(path: Path) -> None:
    import matplotlib.image as mpimg
    import numpy as np
    img = mpimg.imread(path)
    assert img.shape[0] > 500 and img.shape[1] > 900
    # drawn, not blank: many distinct colours, including the coverage heat map's green
    flat = (img[..., :3] * 255).astype(int).reshape(-1, 3)
    assert len(np.unique(flat, axis=0)) > 50
    green = (flat[:, 1] > flat[:, 0] + 30) & (flat[:, 1] > flat[:, 2] + 10)
    assert green.mean() > 0.01


class _FakeSample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self._payload = key, payload
        self.kind = None

    @property
    def payload(self) -> Any:
        data = self._payload

        class P:
            def to_bytes(self) -> bytes:
                return data
        return P()


class _FakeSession:
    """Stands in for a Zenoh session: hands the monitor's subscriber callback to the test."""

    def __init__(self) -> None:
        self.callbacks: list[Any] = []

    def declare_subscriber(self, key: str, cb: Any, **_: Any) -> Any:
        self.callbacks.append(cb)
        return type("Declared", (), {"undeclare": lambda self: None})()

    def liveliness(self) -> Any:
        return self

    def close(self) -> None:
        pass


def test_hostile_telemetry_is_counted_and_the_live_view_goes_on():
    """Anyone on the router may publish on a run's telemetry keys. A sample that is not what
    the world publishes (not an object, a swarm frame without its numbers or poses, a
    coverage map that is not the grid's) is counted by reason and left out; the source
    thread keeps going, and the next real frame reaches the page."""
    import threading

    from antiflock_agents.keys import RunKeys
    from deploy.web import WebMonitor

    web = WebMonitor(0, run="r1")
    fake = _FakeSession()
    web.session = fake  # type: ignore[assignment]
    src = threading.Thread(target=web._live, daemon=True)
    src.start()
    try:
        keys = RunKeys("r1")
        good = {"tick": 3, "t": 0.6, "coverage": 0.1, "instantaneous": 0.1, "alive": 1,
                "uavs": [{"id": 0, "x": 1.0, "y": 2.0, "phi": 0.5, "w": 0.0, "status": "active"}]}
        for key, payload in ((keys.telemetry_swarm, b"[1, 2]"),
                             (keys.telemetry_swarm, json.dumps({"tick": 1, "t": "x", "coverage": 0.1}).encode()),
                             (keys.telemetry_swarm, json.dumps(good | {"uavs": [1, 2]}).encode()),
                             (keys.telemetry_coverage, json.dumps({"tick": 1, "nx": 10**9, "ny": 1,
                                                                   "covered": ""}).encode()),
                             (keys.telemetry_events, json.dumps({"event": 3}).encode()),
                             (keys.telemetry_swarm, b"{not json"),
                             (keys.telemetry_swarm, json.dumps(good).encode())):
            fake.callbacks[0](_FakeSample(key, payload))
        deadline = time.monotonic() + 10
        while "swarm" not in web.hub.latest and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src.is_alive()
        assert json.loads(web.hub.latest["swarm"])["data"] == good
        assert web.rejected.total == 6 and len(web.hub.history) == 1, web.rejected.as_dict()
    finally:
        web.stop.set()
        src.join(5)
        web.close()


def test_the_web_server_refuses_foreign_hosts_too_many_viewers_and_silent_connections(monkeypatch):
    """Served on localhost, the page answers only requests addressed to localhost (a page
    elsewhere that points its name at 127.0.0.1 gets 421); at most MAX_CLIENTS browsers
    follow the stream (the next gets 503); a connection that sends nothing is closed after
    REQUEST_TIMEOUT_S instead of holding its thread for ever."""
    import http.client
    import socket
    import threading

    from deploy import web as webmod

    monkeypatch.setattr(webmod, "MAX_CLIENTS", 1)
    monkeypatch.setattr(webmod, "REQUEST_TIMEOUT_S", 0.5)
    web = webmod.WebMonitor(0, run="r1")
    server = threading.Thread(target=web.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    server.start()
    try:
        c = http.client.HTTPConnection("127.0.0.1", web.port, timeout=10)
        c.request("GET", "/", headers={"Host": "evil.example:80"})
        assert c.getresponse().status == 421
        c.close()
        first = http.client.HTTPConnection("127.0.0.1", web.port, timeout=10)
        first.request("GET", "/api/stream")
        r1 = first.getresponse()
        assert r1.status == 200 and r1.fp.readline().startswith(b"data: ")
        second = http.client.HTTPConnection("127.0.0.1", web.port, timeout=10)
        second.request("GET", "/api/stream")
        assert second.getresponse().status == 503
        second.close()
        silent = socket.create_connection(("127.0.0.1", web.port), timeout=10)
        t0 = time.monotonic()
        assert silent.recv(1) == b""  # the server closed it
        assert time.monotonic() - t0 < 5
        silent.close()
        first.close()
    finally:
        web.stop.set()
        web.httpd.shutdown()
        server.join(5)
        web.close()


def test_a_damaged_run_directory_is_one_line_before_the_replay_serves(tmp_path):
    """``antiflock monitor --web RUN_DIR`` reads and checks the whole run before it serves:
    a damaged file is one line naming it, exit status 2; a run's own files replay (non-finite
    numbers go as null, which the page's JSON parser takes)."""
    from sim_world.engine import InprocEngine

    InprocEngine(MissionSpec(seed=2, duration_s=4.0, stop_coverage=None), out=tmp_path / "done").run()
    from deploy.web import WebMonitor
    web = WebMonitor(0, replay=tmp_path / "done")
    try:
        assert web.frames is not None and web.frames[0][0] == "scenario" and web.frames[-1][0] == "end"
        json.loads(json.dumps(web.frames, allow_nan=False))
    finally:
        web.close()
    (tmp_path / "done" / "scenario.json").write_text("{")
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "monitor", "--web", "--port", "0",
                        str(tmp_path / "done")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "scenario.json" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "Traceback" not in p.stderr
