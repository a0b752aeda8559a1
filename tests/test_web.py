"""The web view, driven by headless Chromium against a live run and a finished one."""

from __future__ import annotations

import asyncio
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from deploy.launcher import start_router
from deploy.procs import ProcessGroup, free_port

from .zharness import Observer, Run

pytestmark = pytest.mark.integration
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _chromium(url: str, tmp: Path, screenshot: Path | None = None) -> str:
    """Load the page headless and return its DOM. ``hold`` delays the page's load event by 5 s
    (a script the server holds), so the live stream fills the page before the capture."""
    if CHROMIUM is None:
        pytest.skip("Chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={tmp / 'chromium-profile'}", "--window-size=1100,760"]
    if screenshot is not None:
        args += [f"--screenshot={screenshot}"]
    else:
        args += ["--dump-dom"]
    proc = subprocess.run([*args, url + "?hold=5000"], capture_output=True, text=True, timeout=90)
    return proc.stdout




def _start_web(pg: ProcessGroup, *args: str) -> str:
    port = free_port()
    web = pg.start(f"web-{port}", [sys.executable, "-m", "deploy.cli", "monitor", "--web", "--port", str(port),
                                   *args], pipe_stdout=True)
    line = web.wait_line(lambda s: s.startswith("READY"), timeout=30)
    return line.split()[1]


async def test_web_view_shows_a_live_run(tmp_path, pg):
    if CHROMIUM is None:
        pytest.skip("Chromium is not installed (Debian package 'chromium'; .ci/run installs it)")
    spec = MissionSpec(seed=1, duration_s=900.0, stop_coverage=None, obstacles=PAPER_OBSTACLES, deadline_s=5.0)
    async with asyncio.timeout(150):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(130)  # the scenario is republished every 25 ticks: the page has it
            url = _start_web(pg, run.run_id, "--connect", ep)
            dom = await asyncio.to_thread(_chromium, url, tmp_path)
            shot = tmp_path / "live.png"
            await asyncio.to_thread(_chromium, url, tmp_path, shot)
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
    url = _start_web(pg, str(tmp_path / "done"))
    dom = await asyncio.to_thread(_chromium, url, tmp_path)
    assert "antiflock — done" in dom and "ended" in dom
    assert "tick 300" in dom and "uavs 4" in dom and 'class="failed"' in dom and "uav_failed" in dom
    shot = tmp_path / "replay.png"
    await asyncio.to_thread(_chromium, url, tmp_path, shot)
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
