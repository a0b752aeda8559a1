"""Experiments on a Dask cluster (``antiflock experiment … --cluster``): a real scheduler and two
workers on loopback give the rows of the local mode, also when a worker is killed mid-sweep;
the address is checked, a missing extra is one line, and what a worker sends back is checked.

Every process is started by the test and killed and reaped in ``finally``; readiness is the
scheduler file and the workers' "Registered" lines; each test has a hard timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import zlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from deploy.cli import main
from deploy.procs import python_cmd

from .zharness import leftover_pids, leftovers, wait_gone

SCEN = Path(__file__).parent.parent / "deploy" / "scenarios" / "paper-baseline.toml"

def exp_file(tmp_path: Path) -> Path:
    """Four short single-process runs (30 s simulated, about half a second each)."""
    p = tmp_path / "exp.toml"
    p.write_text(textwrap.dedent(f"""
        name = "cl"
        seeds = 2
        scenarios = ["{SCEN}"]
        [grid]
        duration = [30.0]
        "params.k_s" = [0.4, 0.6]
    """))
    return p


def rows_of(path: Path) -> list[dict[str, str]]:
    """results.csv without the wall time (the one column that differs between machines)."""
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def local_rows(tmp_path: Path) -> list[dict[str, str]]:
    out = tmp_path / "local"
    assert main(["experiment", str(exp_file(tmp_path)), "--out", str(out), "--workers", "1"]) == 0
    return rows_of(out / "results.csv")


async def until(cond: Callable[[], object], what: str, cl: Cluster | None = None) -> object:
    """Until ``cond()`` is true (a file, a line): checked every 20 ms, bounded by the test's
    timeout; a process of ``cl`` that exits meanwhile fails the test at once, with its log."""
    while not (v := cond()):
        for name, p in (cl.procs.items() if cl else ()):
            assert p.poll() is None, f"{name} exited ({p.returncode}) before {what}:\n{cl.log(name)[-3000:]}"
        await asyncio.sleep(0.02)
    return v


@dataclass
class Cluster:
    tmp: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    address: str = ""

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> None:
        with open(self.tmp / f"{name}.log", "wb") as log:
            self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                                env={**os.environ, **(env or {})})

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def scheduler_address(self) -> str:
        try:
            return str(json.loads((self.tmp / "scheduler.json").read_text())["address"])
        except (OSError, ValueError, KeyError):
            return ""

    def worker_tmp(self, i: int) -> Path:
        return self.tmp / f"worker-{i}-tmp"


@contextlib.asynccontextmanager
async def dask_cluster(tmp_path: Path, workers: int = 2) -> AsyncIterator[Cluster]:
    """A scheduler (port 0: picked at runtime; its address read from the scheduler file) and
    ``workers`` workers, one thread each, no nanny (a worker is one process, to kill), each
    with a temporary directory of its own; all on 127.0.0.1, no dashboards."""
    cl = Cluster(tmp_path / "cluster")
    cl.tmp.mkdir()
    try:
        cl.start("scheduler", [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file", str(cl.tmp / "scheduler.json")])
        cl.address = str(await until(cl.scheduler_address, "the scheduler file", cl))
        for i in range(workers):
            cl.worker_tmp(i).mkdir()
            cl.start(f"worker-{i}", [sys.executable, "-m", "distributed.cli.dask_worker", cl.address,
                                     "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                                     "--name", f"w{i}", "--local-directory", str(cl.tmp / f"worker-{i}-space"),
                                     "--death-timeout", "60"], env={"TMPDIR": str(cl.worker_tmp(i))})
        for i in range(workers):
            await until(lambda i=i: "Registered to" in cl.log(f"worker-{i}"), f"worker {i} registered", cl)
        yield cl
    finally:
        for p in cl.procs.values():
            if p.poll() is None:
                p.kill()
        for p in cl.procs.values():
            p.wait(timeout=30)
        async with asyncio.timeout(30):
            await wait_gone(leftover_pids(str(tmp_path)))
        assert leftovers(str(tmp_path)) == [], "a process of the cluster was left behind"


async def sweep(argv: list[str]) -> tuple[int, str, str]:
    """The CLI in a process of its own (killed and reaped if the test's timeout strikes)."""
    proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    try:
        out, err = await proc.communicate()
        return int(proc.returncode or 0), out.decode(), err.decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


# two runs that fail, through the Python API on the cluster: sys.argv = [TMP, ADDRESS]; prints their rows
_FAILING = """
import json, sys
from dataclasses import replace
from pathlib import Path
from antiflock_agents.mission import MissionSpec
from antiflock_agents.params import Params
from deploy.experiment import Job, run_jobs
tmp, address = Path(sys.argv[1]), sys.argv[2]
crowded = replace(MissionSpec(), uavs=5, duration_s=30.0, params=Params(area_w=400.0, area_h=400.0, safe=True))
jobs = [Job("gone", str(tmp / "gone.toml"), (), 1), Job("crowded", "", (), 1, "inproc", crowded)]
rows = run_jobs(jobs, tmp / "failing", None, "failing", cluster=address)
print(json.dumps([{k: r[k] for k in ("status", "failure", "failure_log")} for r in rows]))
"""


@pytest.mark.integration
async def test_a_sweep_on_a_dask_cluster_gives_the_local_rows_resumes_and_records_failures(tmp_path):
    async with asyncio.timeout(90):
        expected = local_rows(tmp_path)
        exp, out = exp_file(tmp_path), tmp_path / "cluster-out"
        async with dask_cluster(tmp_path) as cl:
            rc, stdout, err = await sweep(python_cmd("experiment", str(exp), "--out", str(out), "--cluster",
                                                     cl.address, "--workers", "2"))
            assert rc == 0, err
            assert stdout.strip() == str(out / "results.csv")
            assert rows_of(out / "results.csv") == expected
            runs = sorted((out / "runs").iterdir())
            assert len(runs) == 4 and all((r / "trajectory.csv").stat().st_size > 0 for r in runs)
            # the runs came back as files: the workers' temporary directories are empty again
            assert [p for i in range(2) for p in cl.worker_tmp(i).iterdir()] == []
            # resumable: a run that died midway is run again, the finished ones are kept
            kept = {r.name: (r / "summary.json").stat().st_mtime_ns for r in runs[1:]}
            (runs[0] / "summary.json").write_text(json.dumps({"finished": False}))
            rc, _, err = await sweep(python_cmd("experiment", str(exp), "--out", str(out), "--cluster", cl.address))
            assert rc == 0, err
            assert {r.name: (r / "summary.json").stat().st_mtime_ns for r in runs[1:]} == kept
            assert json.loads((runs[0] / "summary.json").read_text())["finished"] is True
            assert rows_of(out / "results.csv") == expected
            # failures: a scenario file gone (found here), a mission that cannot start (on a worker)
            rc, stdout, err = await sweep([sys.executable, "-c", _FAILING, str(tmp_path), cl.address])
            assert rc == 0, err
            gone, crowded = json.loads(stdout)
            assert gone["status"] == crowded["status"] == "failed"
            assert "gone.toml" in gone["failure"] and "cannot place 5 UAVs" in crowded["failure"]
            log = Path(crowded["failure_log"]).read_text()
            assert "Traceback" in log and "on worker host" in log


@pytest.mark.integration
async def test_a_worker_killed_mid_sweep_loses_no_run(tmp_path):
    async with asyncio.timeout(90):
        expected = local_rows(tmp_path)
        exp, out = exp_file(tmp_path), tmp_path / "cluster-out"
        async with dask_cluster(tmp_path) as cl:
            task = asyncio.create_task(sweep(python_cmd("experiment", str(exp), "--out", str(out), "--cluster",
                                                        cl.address)))
            try:
                # a worker is mid-run when its temporary directory holds a run: kill that one
                def busy() -> int | None:
                    for i in range(2):
                        if any(p.name.startswith("antiflock-run-") for p in cl.worker_tmp(i).iterdir()):
                            return i + 1
                    return None

                victim = int(str(await until(busy, "a worker running a run", cl))) - 1
                os.kill(cl.procs[f"worker-{victim}"].pid, signal.SIGKILL)
                assert cl.procs[f"worker-{victim}"].wait(timeout=10) == -signal.SIGKILL
                rc, _, err = await task
            finally:
                if not task.done():
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
            assert rc == 0, err
            # the killed worker left its run unfinished behind; the other one ran it again
            assert any(p.name.startswith("antiflock-run-") for p in cl.worker_tmp(victim).iterdir())
            assert rows_of(out / "results.csv") == expected
            assert all(json.loads((r / "summary.json").read_text())["finished"] for r in (out / "runs").iterdir())


@pytest.mark.parametrize("address", ["127.0.0.1:8786", "http://127.0.0.1:8786", "tcp://:8786", "tcp://host",
                                     "tcp://host:0", "tcp://host:99999", "tcp://host:8786/x", "tcp://u@host:8786",
                                     "tcp://ho st:8786", "tcp://host:port"])
def test_a_bad_cluster_address_is_one_line_naming_the_option(tmp_path, capsys, address):
    with pytest.raises(SystemExit) as ei:
        main(["experiment", str(exp_file(tmp_path)), "--cluster", address])
    err = capsys.readouterr().err
    assert ei.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "--cluster" in err and "tcp://HOST:PORT" in err


def test_good_cluster_addresses_pass():
    from deploy.cluster import check_address

    for a in ("tcp://127.0.0.1:8786", "tcp://sched.lab.example:1", "tcp://[::1]:8786"):
        assert check_address(a) == a


def test_without_distributed_the_cli_names_the_extra_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    out = tmp_path / "out"
    assert main(["experiment", str(exp_file(tmp_path)), "--out", str(out), "--cluster", "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "antiflock[cluster]" in err and "Traceback" not in err
    assert not out.exists()  # nothing was started


def test_no_scheduler_at_the_address_is_a_run_error(tmp_path):
    from antiflock_agents.errors import RunError
    from deploy.cluster import run_on_cluster
    from deploy.experiment import load_experiment
    from deploy.procs import free_port

    jobs = load_experiment(exp_file(tmp_path)).jobs
    with pytest.raises(RunError, match="no Dask scheduler answered"):
        run_on_cluster(jobs, tmp_path, f"tcp://127.0.0.1:{free_port()}", None, lambda o: None, timeout_s=1.0)


def test_what_a_worker_sends_back_is_checked_before_anything_is_written(tmp_path):
    from deploy.cluster import pack, unpack

    src = tmp_path / "src"
    (src / "logs").mkdir(parents=True)
    (src / "summary.json").write_text('{"finished": true}')
    (src / "logs" / "world.log").write_text("hello")
    run_dir = tmp_path / "runs" / "r1"
    unpack(pack(src), run_dir)
    assert (run_dir / "logs" / "world.log").read_text() == "hello"
    good = zlib.compress(b"x")
    for files in ({"../escape": good}, {"/abs": good}, {"a/../../b": good}, {"": good}, {"a//b": good},
                  {"ok": "not bytes"}, {"ok": b"not zlib"}, ["not a dict"], {("t",): good}):
        with pytest.raises(ValueError):
            unpack(files, tmp_path / "runs" / "r2")
    assert not (tmp_path / "runs" / "r2").exists() and not (tmp_path / "escape").exists()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r1"]  # no half-written directory


def test_a_run_that_fails_on_a_worker_comes_back_with_its_reason_and_traceback(tmp_path):
    from deploy.cluster import remote_attempt, unpack
    from deploy.experiment import Job, failure, record

    job = Job("gone", str(tmp_path / "no-such-scenario.toml"), (), 1)
    outcome, files = remote_attempt(job)
    assert not outcome.ok and "no-such-scenario.toml" in outcome.reason and len(outcome.reason.splitlines()) == 1
    assert "Traceback" in outcome.detail and "on worker host" in outcome.detail
    run_dir = tmp_path / "runs" / job.run_id
    unpack(files, run_dir)
    record(run_dir, outcome)
    info = failure(run_dir)
    assert info is not None and info["reason"] == outcome.reason
    assert "Traceback" in Path(info["log"]).read_text()
