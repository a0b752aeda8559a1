"""A world that resumes: checkpoints of a lockstep run, and continuing a killed run.

The checkpoint module's reader is hostile-input tested like every other reader; its writes
are atomic under a real SIGKILL; and a lockstep run whose world is SIGKILLed after a
checkpoint continues with ``antiflock run --resume`` to a trajectory byte-identical to the
run that was never killed — across a scripted restart after the checkpoint (that UAV's new
process starts empty, as a restart does; the others rebuild theirs).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import Event, MissionSpec
from deploy.procs import free_port, live_processes, python_cmd
from deploy.scenario import load_scenario
from sim_world.checkpoint import CHECKPOINT, Checkpoint, read_checkpoint, rebuild, rebuild_core, write_checkpoint
from sim_world.engine import InprocEngine
from sim_world.recording import RECORDED

from .test_integration import run_metrics
from .zharness import Observer, cli_child

DIGEST = "ab" * 32


def _run_dir(tmp_path: Path, sizes: tuple[int, int, int] = (100, 100, 100)) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    for name, n in zip(RECORDED, sizes, strict=True):
        (d / name).write_bytes(b"x" * n)
    return d


def _cp(tick: int = 7, offsets: dict[str, int] | None = None) -> Checkpoint:
    return Checkpoint("r-1", tick, offsets or dict.fromkeys(RECORDED, 50), DIGEST)


def test_a_checkpoint_reads_back_as_written(tmp_path):
    d = _run_dir(tmp_path)
    write_checkpoint(d, _cp())
    assert read_checkpoint(d) == _cp()
    assert not list(d.glob("*.tmp"))


@pytest.mark.parametrize("mutate, field", [
    (lambda c: c.update(tick=-1), "tick"),
    (lambda c: c.update(tick=True), "tick"),
    (lambda c: c.update(tick=1e3), "tick"),
    (lambda c: c.update(schema=2), "schema"),
    (lambda c: c.update(run_id="../../etc"), "run_id"),
    (lambda c: c.update(digest="zz"), "digest"),
    (lambda c: c.update(extra=1), "extra"),
    (lambda c: c.pop("offsets"), "offsets"),
    (lambda c: c["offsets"].pop("events.jsonl"), "offsets"),
    (lambda c: c["offsets"].update({"metrics.csv": 10**6}), "offsets.metrics.csv"),
    (lambda c: c["offsets"].update({"trajectory.csv": -3}), "offsets.trajectory.csv"),
    (lambda c: c["offsets"].update({"trajectory.csv": float("nan")}), "offsets.trajectory.csv"),
], ids=["negative-tick", "bool-tick", "float-tick", "schema", "run-id", "digest", "unknown-key", "no-offsets",
        "missing-file-offset", "past-the-end", "negative-offset", "nan-offset"])
def test_a_damaged_or_forged_checkpoint_is_one_error_naming_the_field(tmp_path, mutate, field):
    d = _run_dir(tmp_path)
    data = _cp().to_dict()
    mutate(data)
    (d / CHECKPOINT).write_text(json.dumps(data))
    with pytest.raises(ConfigError) as e:
        read_checkpoint(d)
    assert str(e.value).startswith(f"{d / CHECKPOINT}: {field}") and "\n" not in str(e.value), str(e.value)


@pytest.mark.parametrize("content", [b"", b"{", b"[1, 2]", b"\xff\xfe", b"[" * 60_000, b" " * 70_000],
                         ids=["empty", "truncated", "not-an-object", "not-utf8", "deeply-nested", "huge"])
def test_a_checkpoint_that_is_not_one_is_refused(tmp_path, content):
    d = _run_dir(tmp_path)
    (d / CHECKPOINT).write_bytes(content)
    with pytest.raises(ConfigError, match=str(d / CHECKPOINT)):
        read_checkpoint(d)


def test_no_checkpoint_says_why(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        read_checkpoint(_run_dir(tmp_path))


def test_a_kill_during_a_checkpoint_leaves_the_previous_one(tmp_path):
    """A real SIGKILL of a process writing checkpoints as fast as it can: whenever it dies,
    the checkpoint on disk is a whole one (the last renamed), never a torn write."""
    d = _run_dir(tmp_path, (10**6, 10**6, 10**6))
    code = ("import sys; from pathlib import Path; from sim_world.checkpoint import Checkpoint, write_checkpoint;"
            "from sim_world.recording import RECORDED\n"
            "d = Path(sys.argv[1])\n"
            "for k in range(10**9):\n"
            "    write_checkpoint(d, Checkpoint('r-1', k, dict.fromkeys(RECORDED, k % 10**6), 'ab' * 32))\n"
            "    if k == 20: print('GO', flush=True)\n")
    for _ in range(5):
        with subprocess.Popen([sys.executable, "-c", code, str(d)], stdout=subprocess.PIPE) as p:
            try:
                assert p.stdout is not None and p.stdout.readline() == b"GO\n"
            finally:
                p.send_signal(signal.SIGKILL)
                p.wait(timeout=30)
        cp = read_checkpoint(d)
        assert cp.tick >= 20 and cp.offsets == dict.fromkeys(RECORDED, cp.tick % 10**6)


def test_a_rebuild_is_checked_against_the_recorded_state():
    spec = MissionSpec(seed=4, duration_s=20.0, stop_coverage=None)
    with pytest.raises(ConfigError, match="digest: the state rebuilt"):
        rebuild(spec, Checkpoint("r-1", 30, dict.fromkeys(RECORDED, 0), DIGEST))
    with pytest.raises(ConfigError, match="nothing is left to resume"):
        rebuild(spec, Checkpoint("r-1", spec.max_ticks, dict.fromkeys(RECORDED, 0), DIGEST))
    killed = MissionSpec(seed=4, duration_s=20.0, stop_coverage=None, events=(Event(2.0, "kill", uav=1),))
    with pytest.raises(ConfigError, match="UAV 1 is not flying at tick 30"):
        rebuild_core(killed, 1, 30)


def test_the_resume_options_refuse_what_they_cannot_do(tmp_path):
    run = _run_dir(tmp_path)
    for argv, msg in ((["world", "--resume", str(run), "--run-id", "r-1"], "no checkpoint"),
                      (["world", "--resume", str(run), "--run-id", "r-1", "--out", str(tmp_path)], "--out: cannot be"),
                      (["world", "--run-id", "r-1"], "--scenario: is required (or --resume RUN-DIR)"),
                      (["run", "--resume", str(run), "--seed", "3"], "--seed: cannot be given with --resume"),
                      (["run", "--resume", str(tmp_path / "nope")], "not a run directory")):
        p = subprocess.run(python_cmd(*argv), capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, (argv, p.stderr)


@pytest.mark.long
@pytest.mark.integration
async def test_a_killed_world_resumes_and_the_run_is_byte_identical_to_the_uninterrupted_one(tmp_path, pg):
    scen = tmp_path / "s.toml"
    scen.write_text('seed = 17\n[mission]\nduration = 100.0\nstop_coverage = false\n'
                    '[[events]]\nat = 60.0\nkind = "restart"\nuav = 2\n')  # tick 300, after the checkpoint
    spec = load_scenario(str(scen)).spec
    out = tmp_path / "run"
    async with asyncio.timeout(240):
        ep = f"tcp/127.0.0.1:{free_port()}"
        r = pg.start("router", python_cmd("router", "--listen", ep), pipe_stdout=True)
        await asyncio.to_thread(r.wait_line, lambda s: s.startswith("READY"), 30)
        common = ["--connect", ep, "--quiet", "--no-plots"]
        with cli_child(python_cmd("run", str(scen), "--out", str(out), *common), leftovers_of=str(out)) as first:
            assert first.stderr is not None
            while "run id" not in (line := await asyncio.to_thread(first.stderr.readline)):
                assert line, "the run ended before it said its run id"
            run_id = line.split("run id ")[1].split(",")[0]
            async with Observer(ep, run_id) as obs:
                await obs.until_event(lambda e: e["event"] == "checkpoint" and e["tick"] >= 199)
            worlds = [pid for pid, cmd in live_processes(str(out)) if cmd.startswith("antiflock world")]
            assert len(worlds) == 1, live_processes(str(out))
            os.kill(worlds[0], signal.SIGKILL)
            rc = await asyncio.to_thread(first.wait, 60)
            assert rc == 1 and "the world exited with status -9" in first.stderr.read()
        cp = read_checkpoint(out)
        assert cp.tick >= 199
        written = len((out / "metrics.csv").read_text().splitlines()) - 1
        assert written >= cp.tick + 1  # ticks past the checkpoint, to be cut and written again
        with cli_child(python_cmd("run", "--resume", str(out), *common), leftovers_of=str(out)) as again:
            assert await asyncio.to_thread(again.wait, 180) == 0, again.stderr.read() if again.stderr else ""
    InprocEngine(spec, out=tmp_path / "inproc").run()
    assert (out / "trajectory.csv").read_bytes() == (tmp_path / "inproc" / "trajectory.csv").read_bytes()
    assert (out / "metrics.csv").read_bytes() == (tmp_path / "inproc" / "metrics.csv").read_bytes()
    # the per-run metrics too: the world's ground truth and the agents' ages are rebuilt from tick 0
    assert run_metrics(out) == run_metrics(tmp_path / "inproc")
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["resumed_from"] == cp.tick and s["ticks"] == 501 and s["restarts"] == 1, s
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds.count("run_started") == 1 and kinds.count("run_resumed") == 1 and kinds.count("run_ended") == 1
    assert [e["tick"] for e in events if e["event"] == "uav_restarted"] == [300]
    assert (out / "logs").is_dir() and (out / f"logs-resume-{cp.tick}").is_dir()  # the killed run's logs are kept


@pytest.mark.integration
@pytest.mark.parametrize("role", ["agent", "world"])
async def test_a_signal_ends_a_rebuild_at_once(tmp_path, pg, role):
    """Rebuilding a long run's state is a computation in a thread: SIGTERM still ends it
    within a second (exit 130, one line), and nothing is written."""
    spec = MissionSpec(seed=5, duration_s=20000.0, stop_coverage=None)
    run = _run_dir(tmp_path, (10**6, 10**6, 10**6))
    (run / "scenario.json").write_text(json.dumps(spec.to_dict()))
    write_checkpoint(run, Checkpoint("r-1", 90_000, dict.fromkeys(RECORDED, 10), DIGEST))
    before = {p.name: p.stat().st_size for p in run.iterdir()}
    async with asyncio.timeout(60):
        ep = f"tcp/127.0.0.1:{free_port()}"
        r = pg.start("router", python_cmd("router", "--listen", ep), pipe_stdout=True)
        await asyncio.to_thread(r.wait_line, lambda s: s.startswith("READY"), 30)
        argv = (["agent", "--id", "1", "--scenario", str(run / "scenario.json"), "--resume-at", "90000", "-v"]
                if role == "agent" else ["world", "--resume", str(run), "-v"])
        with cli_child(python_cmd(*argv, "--run-id", "r-1", "--connect", ep)) as p:
            assert p.stderr is not None
            while "rebuilding" not in (line := await asyncio.to_thread(p.stderr.readline)):
                assert line, "it ended before it rebuilt"
            p.send_signal(signal.SIGTERM)
            rc = await asyncio.to_thread(p.wait, 5)
            rest = p.stderr.read()
    assert rc == 130, rest
    assert ("interrupted while rebuilding" if role == "world" else "interrupted (while rebuilding") in rest, rest
    assert "Traceback" not in rest
    assert {p.name: p.stat().st_size for p in run.iterdir()} == before


def test_only_the_first_process_of_each_uav_of_a_resumed_run_rebuilds():
    from deploy.supervisor import resume_options

    again = resume_options([0, 2], 199)
    assert again(0) == ["--resume-at", "199"] and again(0) == []  # a scripted restart later starts empty
    assert again(1) == [] and again(2) == ["--resume-at", "199"]
    assert resume_options([0], None)(0) == []  # not a resumed run
