"""Watching a live run: `antiflock monitor` and the stock zenoh-cli commands of docs/monitoring.md."""

from __future__ import annotations

import asyncio
import json
import os
import re
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from antiflock_agents.mission import MissionSpec
from deploy.launcher import start_router
from deploy.monitor import show_finished

from .zharness import Observer, Run

pytestmark = pytest.mark.integration
ZENOH = shutil.which("zenoh") or str(Path(sys.executable).parent / "zenoh")




def _lines_until(proc: subprocess.Popen[bytes], pred, timeout: float) -> list[str]:
    """Read a child's stdout until a line satisfies ``pred`` (event-driven, select)."""
    assert proc.stdout is not None
    fd, buf, lines = proc.stdout.fileno(), b"", []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], deadline - time.monotonic())
        if not ready:
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        buf += chunk
        *done, buf = buf.split(b"\n")
        for raw in done:
            lines.append(raw.decode(errors="replace"))
            if pred(lines[-1]):
                return lines
    raise AssertionError(f"no matching line within {timeout} s; got {lines[-5:]}")


async def test_monitor_and_zenoh_cli_show_a_live_run(tmp_path, pg):
    spec = MissionSpec(seed=1, duration_s=600.0, stop_coverage=None)
    async with asyncio.timeout(120):
        ep = start_router(pg)
        run = Run(tmp_path, spec, pg, ep)
        async with Observer(ep, run.run_id) as obs:
            run.start_all()
            await obs.until_tick(20)
        # antiflock monitor, following the run by its id
        mon = await asyncio.to_thread(subprocess.run, [
            sys.executable, "-m", "deploy.cli", "monitor", run.run_id, "--connect", ep, "--frames", "6",
            "--plain"], capture_output=True, text=True, timeout=60)
        assert mon.returncode == 0, mon.stderr
        frame = mon.stdout.strip().split("\n\n\n")[-1] if "\n\n\n" in mon.stdout else mon.stdout
        assert f"run {run.run_id}" in frame and "coverage" in frame
        rows = re.findall(r"^\s+(\d) +[\d.-]+ +[\d.-]+ +-?\d+ +-?[\d.]+ active", mon.stdout, re.M)
        assert {"0", "1", "2", "3", "4"} <= set(rows)

        # the documented zenoh-cli commands (docs/monitoring.md)
        common = [ZENOH, "--mode", "client", "--connect", ep, "--cfg", "scouting/multicast/enabled:false"]
        sub = subprocess.Popen([*common, "subscribe", "--decoder", "text", "-k",
                                f"antiflock/{run.run_id}/telemetry/swarm"], stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL)
        try:
            lines = await asyncio.to_thread(_lines_until, sub, lambda s: '"tick"' in s, 30)
            tel = json.loads(lines[-1][lines[-1].index("{"):])
            assert tel["alive"] == 5 and len(tel["uavs"]) == 5 and 0 < tel["coverage"] < 1
        finally:
            sub.kill()
            sub.wait()
            assert sub.stdout is not None
            sub.stdout.close()
        live = await asyncio.to_thread(subprocess.run, [*common, "liveliness", "get", "-k",
                                                        f"antiflock/{run.run_id}/alive/**", "-t", "3"],
                                       capture_output=True, text=True, timeout=30)
        keys = {json.loads(x)["key"] for x in live.stdout.splitlines() if x.startswith("{")}
        # one token per process, ending in its Zenoh id: the world's and each agent's
        shapes = {k.rsplit("/", 1)[0] for k in keys}
        assert shapes == {f"antiflock/{run.run_id}/alive/world"} | {
            f"antiflock/{run.run_id}/alive/agent/{i}" for i in range(5)}
        assert len(keys) == 6 and all(re.fullmatch(r"[0-9a-f]{1,32}", k.rsplit("/", 1)[1]) for k in keys)


def test_monitor_shows_a_finished_run(tmp_path):
    from antiflock_agents.mission import Event
    from sim_world.engine import InprocEngine
    InprocEngine(MissionSpec(seed=2, duration_s=30.0, stop_coverage=None, events=(Event(10.0, "kill", uav=3),)),
                 out=tmp_path / "r").run()
    import io
    buf = io.StringIO()
    assert show_finished(tmp_path / "r", buf) == 0
    text = buf.getvalue()
    assert "(ended)" in text and "tick 150" in text and "live UAVs 4" in text
    assert re.search(r"^\s+3 .* failed", text, re.M) and "uav_failed" in text


def test_monitor_of_a_damaged_run_directory_is_one_line_naming_the_file(tmp_path, capfd):
    """A run directory's files may be damaged or written by anybody: a summary, a table that
    is not a run's is one line naming the file (exit 2); event lines and agent entries that
    are not a run's are left out, and the rest is shown."""
    import shutil

    from deploy.cli import main
    from sim_world.engine import InprocEngine

    InprocEngine(MissionSpec(uavs=2, duration_s=2.0, stop_coverage=None), out=tmp_path / "r").run()
    cases = {"summary.json": [b"[[[[", b"NaN", b"[1]", b"{\"a\": 1" + b"0" * 400 + b"}"],
             "trajectory.csv": [b"", b"tick,uav\n1,2\n", b"\xff\xfe",
                                b"tick,t,uav,x,y,phi,w,alive\nnan,0,0,0,0,0,0,1\n"],
             "metrics.csv": [b"tick,t\n", b"tick,t,coverage,instantaneous,alive\n"]}
    for name, payloads in cases.items():
        for payload in payloads:
            d = tmp_path / "bad"
            shutil.rmtree(d, ignore_errors=True)
            shutil.copytree(tmp_path / "r", d)
            (d / name).write_bytes(payload)
            assert main(["monitor", str(d)]) == 2, (name, payload)
            err = capfd.readouterr().err.strip().splitlines()
            assert len(err) == 1 and name in err[0] and "Traceback" not in err[0], (name, payload, err)
    d = tmp_path / "odd"
    shutil.copytree(tmp_path / "r", d)
    summary = json.loads((d / "summary.json").read_text())
    summary["agents"] = {"0": {"known": "x", "neighbours": "y"}, "x": 1, "1": [2]}
    (d / "summary.json").write_text(json.dumps(summary))
    with open(d / "events.jsonl", "ab") as f:
        f.write(b"not json\n[1]\n{\"event\": 3, \"t\": 1}\n{\"event\": \"late\", \"t\": \"x\"}\n"
                b"{\"event\": \"forged_but_well_formed\", \"t\": 1.5, \"tick\": 7}\n")
    import io

    buf = io.StringIO()
    assert show_finished(d, buf) == 0
    text = buf.getvalue()
    assert "(ended)" in text and "forged_but_well_formed" in text and "late" not in text


def test_a_run_killed_while_writing_a_row_is_shown_up_to_its_last_whole_line(tmp_path):
    """A run killed in the middle of a row leaves a last line without its newline: the
    monitor (and the web replay) read the run up to its last whole line, not refuse it."""
    import io

    from sim_world.engine import InprocEngine

    InprocEngine(MissionSpec(uavs=2, duration_s=2.0, stop_coverage=None), out=tmp_path / "r").run()
    for name in ("trajectory.csv", "metrics.csv"):
        raw = (tmp_path / "r" / name).read_bytes()
        (tmp_path / "r" / name).write_bytes(raw[:-7])  # the last row torn
    buf = io.StringIO()
    assert show_finished(tmp_path / "r", buf) == 0
    assert "tick 9 " in buf.getvalue(), buf.getvalue()  # tick 10's rows were the torn ones
