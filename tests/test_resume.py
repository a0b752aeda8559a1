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
from sim_world.recording import METRICS_HEADER, RECORDED, TRAJ_HEADER, RunRecorder

from .test_integration import run_metrics
from .zharness import Observer, cli_child

DIGEST = "ab" * 32


def _lines(tick: int = 7, last: int | None = None, first: int | None = None,
           uavs: int = 2) -> tuple[dict[str, str], dict[int, dict[str, int]]]:
    """A run's record as a world writes it (headers, one metrics row a tick, one trajectory
    row per UAV a tick, an event every other tick), ticks ``first`` (default: a few before
    ``tick``) to ``last`` (default: two after it); and the offsets at the end of each of
    those ticks, as a checkpoint of that tick names them."""
    files: dict[str, list[str]] = {"metrics.csv": [METRICS_HEADER], "trajectory.csv": [TRAJ_HEADER],
                                   "events.jsonl": []}
    size = dict.fromkeys(files, 0)
    size["metrics.csv"], size["trajectory.csv"] = len(METRICS_HEADER), len(TRAJ_HEADER)
    ends: dict[int, dict[str, int]] = {}
    for k in range(max(0, tick - 3) if first is None else first, (tick + 2 if last is None else last) + 1):
        new = {"metrics.csv": [f"{k},{k * 0.2!r},0.5,0.01,{uavs},42.0,0\n"],
               "trajectory.csv": [f"{k},{k * 0.2!r},{u},1.0,2.0,0.5,0.0,1,3.0,4.0\n" for u in range(uavs)],
               "events.jsonl": [json.dumps({"tick": k, "t": k * 0.2, "event": "x"}) + "\n"] if k % 2 == 0 else []}
        for name, lines in new.items():
            files[name] += lines
            size[name] += sum(len(x) for x in lines)
        ends[k] = dict(size)
    return {name: "".join(lines) for name, lines in files.items()}, ends


def _run_dir(tmp_path: Path, tick: int = 7, last: int | None = None, first: int | None = None) -> Path:
    """A run directory whose record goes on past ``tick`` (what resuming cuts)."""
    d = tmp_path / "run"
    d.mkdir(exist_ok=True)
    for name, text in _lines(tick, last, first)[0].items():
        (d / name).write_text(text)
    return d


def _cp(tick: int = 7, offsets: dict[str, int] | None = None) -> Checkpoint:
    return Checkpoint("r-1", tick, offsets or _lines(tick)[1][tick], DIGEST)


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


def _victim(tmp_path: Path) -> Path:
    v = tmp_path / "victim.txt"
    v.write_text("not the run's\n" * 100)
    return v


_OTHER_TICK = {6: "metrics.csv", 8: "events.jsonl"}


@pytest.mark.parametrize("case, field, says", [
    ("events-symlink", "offsets.events.jsonl", "symbolic link"),
    ("events-directory", "offsets.events.jsonl", "a directory"),
    ("mid-line", "offsets.metrics.csv", "does not end a line"),
    ("header-cut", "offsets.trajectory.csv", "not a row of tick 7"),
    ("inside-tick-7", "offsets.trajectory.csv", "the cut would lose it"),
    ("events-cut-early", "offsets.events.jsonl", "the cut would lose it"),
    ("no-events", "offsets.events.jsonl", "the cut would lose it"),
    ("not-its-header", "offsets.metrics.csv", "does not begin with its header"),
    ("another-tick-row", "offsets.metrics.csv", "not a row of tick 7"),
    ("a-later-event", "offsets.events.jsonl", "not an event of tick 7 or earlier"),
])
def test_a_run_directory_whose_record_is_not_the_checkpoints_is_refused(tmp_path, case, field, says):
    """Resuming cuts the recorded files back to the checkpoint's offsets and appends to
    them: a file that is not the run directory's own (a link out of it, a FIFO, a device, a
    directory), or an offset that does not end the record of the checkpoint's tick (inside
    a line, in the header, at another tick's row), is one error naming the field, found
    before anything is flown or cut; nothing outside the run directory is touched."""
    d = _run_dir(tmp_path)
    victim = _victim(tmp_path)
    offsets = _lines()[1][7]
    if case == "events-symlink":
        (d / "events.jsonl").unlink()
        (d / "events.jsonl").symlink_to(victim)
        offsets["events.jsonl"] = 0
    elif case == "events-directory":
        (d / "events.jsonl").unlink()
        (d / "events.jsonl").mkdir()
        offsets["events.jsonl"] = 0
    elif case == "mid-line":
        offsets["metrics.csv"] -= 3
    elif case == "header-cut":
        offsets["trajectory.csv"] = 0
    elif case == "inside-tick-7":  # after UAV 0's row of tick 7, before UAV 1's
        row = f"7,{7 * 0.2!r},0,1.0,2.0,0.5,0.0,1,3.0,4.0\n"
        offsets["trajectory.csv"] = _lines()[1][6]["trajectory.csv"] + len(row)
    elif case == "events-cut-early":  # after tick 4's event: tick 6's would go
        offsets["events.jsonl"] = _lines()[1][4]["events.jsonl"]
    elif case == "no-events":
        offsets["events.jsonl"] = 0
    elif case == "not-its-header":
        text = (d / "metrics.csv").read_text()
        (d / "metrics.csv").write_text(text.replace("coverage", "covered", 1))
    elif case in ("another-tick-row", "a-later-event"):
        tick = 6 if case == "another-tick-row" else 8
        name = _OTHER_TICK[tick]
        offsets[name] = _lines()[1][tick][name]
    write_checkpoint(d, _cp(7, offsets))
    with pytest.raises(ConfigError) as e:
        read_checkpoint(d)
    msg = str(e.value)
    assert msg.startswith(f"{d / CHECKPOINT}: {field}" if field else f"{d / CHECKPOINT}: ") and says in msg, msg
    assert "\n" not in msg
    assert victim.read_text() == "not the run's\n" * 100


@pytest.mark.parametrize("case", ["fifo", "link-to-dev-zero", "fifo-recorded"])
def test_a_checkpoint_or_record_that_would_be_read_for_ever_is_refused_at_once(tmp_path, case):
    """A FIFO (no writer) or a device has no size to check: read, it blocks for ever or
    fills the memory. Each is refused at once, one line naming it. Read in a child process
    with a timeout and a 2 GiB address space, so that a regression fails rather than hangs."""
    import resource

    d = _run_dir(tmp_path)
    if case == "fifo":
        os.mkfifo(d / CHECKPOINT)
    elif case == "link-to-dev-zero":
        (d / CHECKPOINT).symlink_to("/dev/zero")
    else:
        write_checkpoint(d, _cp())
        (d / "metrics.csv").unlink()
        os.mkfifo(d / "metrics.csv")

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))

    code = ("import sys; from sim_world.checkpoint import read_checkpoint\n"
            "from antiflock_agents.errors import ConfigError\n"
            "try:\n    read_checkpoint(sys.argv[1])\nexcept ConfigError as e:\n    print(e)\n")
    p = subprocess.run([sys.executable, "-c", code, str(d)], capture_output=True, text=True, timeout=60,
                       preexec_fn=limit, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr[-400:]
    says = {"fifo": "a FIFO", "link-to-dev-zero": "symbolic link", "fifo-recorded": "a FIFO"}[case]
    assert says in p.stdout and p.stdout.count("\n") == 1, p.stdout


def test_resuming_never_cuts_a_file_through_a_link(tmp_path):
    """The recorder of a resumed run opens each recorded file itself, not through a link
    (a file swapped for one after the checkpoint was read): it refuses, the target intact."""
    d = _run_dir(tmp_path)
    victim = _victim(tmp_path)
    (d / "events.jsonl").unlink()
    (d / "events.jsonl").symlink_to(victim)
    before = {name: (d / name).stat().st_size for name in ("metrics.csv", "trajectory.csv")}
    with pytest.raises(ConfigError, match=r"offsets\.events\.jsonl: .*symbolic link"):
        RunRecorder(d, {}, resume=dict.fromkeys(RECORDED, 0))
    assert victim.read_text() == "not the run's\n" * 100
    assert {name: (d / name).stat().st_size for name in before} == before  # a refusal cuts nothing
    (d / "events.jsonl").unlink()
    _run_dir(tmp_path)
    (d / "metrics.csv").unlink()
    os.mkfifo(d / "metrics.csv")  # swapped for a FIFO during the rebuild: one error, not a hang or a traceback
    with pytest.raises(ConfigError, match=r"offsets\.metrics\.csv: .*a FIFO"):
        RunRecorder(d, {}, resume=_lines()[1][7])
    (d / "metrics.csv").unlink()
    (d / "metrics.csv").write_text(METRICS_HEADER)  # cut short meanwhile: not padded with zeros
    with pytest.raises(ConfigError, match=r"offsets\.metrics\.csv: .*shorter"):
        RunRecorder(d, {}, resume=_lines()[1][7])
    offsets = _lines()[1][7]
    (tmp_path / "again").mkdir()
    d2 = _run_dir(tmp_path / "again")
    with RunRecorder(d2, {}, resume=offsets) as rec:  # the run's own files: cut to the offsets
        assert rec.sync() == offsets


def test_no_checkpoint_says_why(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint"):
        read_checkpoint(_run_dir(tmp_path))


def test_a_kill_during_a_checkpoint_leaves_the_previous_one(tmp_path):
    """A real SIGKILL of a process writing checkpoints as fast as it can: whenever it dies,
    the checkpoint on disk is a whole one (the last renamed), never a torn write."""
    last = 2000
    d = _run_dir(tmp_path, 0, last, first=0)
    ends = _lines(0, last, first=0)[1]
    (tmp_path / "ends.json").write_text(json.dumps(ends))
    code = ("import json, sys; from pathlib import Path\n"
            "from sim_world.checkpoint import Checkpoint, write_checkpoint\n"
            "d = Path(sys.argv[1]); ends = json.loads(Path(sys.argv[2]).read_text())\n"
            "for k in range(10**9):\n"
            f"    t = 20 + k % {last - 20}\n"
            "    write_checkpoint(d, Checkpoint('r-1', t, ends[str(t)], 'ab' * 32))\n"
            "    if k == 20: print('GO', flush=True)\n")
    for _ in range(5):
        with subprocess.Popen([sys.executable, "-c", code, str(d), str(tmp_path / "ends.json")],
                              stdout=subprocess.PIPE) as p:
            try:
                assert p.stdout is not None and p.stdout.readline() == b"GO\n"
            finally:
                p.send_signal(signal.SIGKILL)
                p.wait(timeout=30)
        cp = read_checkpoint(d)  # a whole checkpoint: its tick and its offsets from one write
        assert cp.tick >= 20 and cp.offsets == ends[cp.tick]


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
    run = _run_dir(tmp_path, 90_000)
    (run / "scenario.json").write_text(json.dumps(spec.to_dict()))
    write_checkpoint(run, _cp(90_000))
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
