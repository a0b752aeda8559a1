"""Experiments: a grid of scenarios × parameter values × seeds, run in parallel, resumable.

An experiment file (TOML, docs/scenarios.md#experiments)::

    name = "gain-sweep"
    engine = "inproc"            # or "zenoh"
    workers = 2                  # default: 2 for inproc (one per core), 1 for zenoh
    seeds = 10                   # 1…10, or a list [1, 5, 9]
    scenarios = ["deploy/scenarios/paper-baseline.toml"]
    coverage_at = [320.0]        # also report AC at these times
    [grid]
    "params.k_s" = [0.3, 0.5, 0.7]
    uavs = [5, 10]

Every run writes its own directory under ``OUT/runs/``; a run whose ``summary.json`` is
finished is kept and skipped when the experiment is started again, so an interrupted
experiment resumes where it stopped. A run that fails is recorded as failed
(``failed.json``: the reason and ``failure.log``, which holds the traceback) and the others go
on; starting the experiment again retries it. ``OUT/results.csv`` has one row per run (a
failed one says ``failed`` and why) and ``OUT/coverage.png`` the mean AC(t) per grid point.
With a Dask scheduler's address the runs go to its workers (deploy/cluster.py).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import datetime as _dt
import itertools
import json
import math
import multiprocessing
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.errors import ConfigError, RunError
from antiflock_agents.mission import LIMITS, MissionSpec, finite_number, name_problem
from sim_world.recording import read_csv, write_json_atomic

from .progress import bar, note
from .scenario import ScenarioError, load_scenario, read_toml
from .settings import apply_settings, canonical
from .stats import fmt_ci

__all__ = ["ExperimentSpec", "Job", "Outcome", "SweepFailed", "apply_overrides", "attempt", "failures", "job_row",
           "load_experiment", "mean_curves", "raise_failures", "record", "run_experiment", "run_jobs"]


@dataclass(frozen=True, slots=True)
class Job:
    """One run: a scenario (file or spec) with overrides and a seed."""

    group: str  # the grid point's label (runs of one group differ only in the seed)
    scenario: str  # a scenario file, or "" with ``spec`` given
    overrides: tuple[tuple[str, Any], ...]
    seed: int
    engine: str = "inproc"
    spec: MissionSpec | None = None
    coverage_at: tuple[float, ...] = ()

    @property
    def run_id(self) -> str:
        safe = "".join(ch if ch.isalnum() or ch in "-._=" else "_" for ch in self.group)
        return f"{safe}__s{self.seed}__{self.engine}"


@dataclass(frozen=True, slots=True)
class ExperimentSpec:
    name: str
    jobs: tuple[Job, ...]
    workers: int
    path: str = ""
    grid: dict[str, list[Any]] = field(default_factory=dict)
    workers_set: bool = False  # the file gave ``workers`` (else ``workers`` is the default)


def apply_overrides(spec: MissionSpec, overrides: Sequence[tuple[str, Any]]) -> MissionSpec:
    """A grid point's values applied through the settings schema (deploy/settings.py): any
    setting a scenario or ``--set`` takes, by the same names."""
    return apply_settings(spec, overrides)


def job_spec(job: Job) -> MissionSpec:
    base = job.spec if job.spec is not None else load_scenario(job.scenario).spec
    return replace(apply_overrides(base, job.overrides), seed=job.seed)


def _coverage_at(metrics: dict[str, np.ndarray], times: Sequence[float]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for t in times:
        sel = metrics["t"] <= t + 1e-9
        out[f"ac_{t:g}s"] = float(metrics["coverage"][sel][-1]) if sel.any() and metrics["t"][-1] >= t - 1e-9 \
            else (float(metrics["coverage"][-1]) if sel.any() else None)
    return out


ROW_KEYS = ("uavs", "ticks", "sim_time_s", "wall_s", "coverage_final", "t90_s", "t95_s", "t99_s", "t95_free_s",
            "t99_free_s", "out_of_area_s", "min_separation_m", "separation_violations", "obstacle_intrusions",
            "time_in_obstacles_s", "messages_sent", "messages_delivered", "messages_dropped", "bytes_per_uav_s",
            "uavs_failed", "neighbour_age_s_mean", "neighbour_age_s_p99", "neighbour_age_samples", "neighbour_age_uavs",
            "map_staleness_mean", "map_staleness_p99", "duplicated_coverage")


MAX_SUMMARY = 64 * 1024 * 1024  # a run's summary.json, read back
TICK_LISTS = ("map_recovery_ticks", "rejoin_convergence_ticks")  # per-event tick counts the studies read


def run_result(run_dir: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]] | str:
    """A finished run's summary and metrics table, read back and checked — or why they are
    not a complete run's (one line): missing, damaged or foreign files, a run not finished,
    or one that did not end by its own end condition (``complete`` false: it is not a
    result; the experiment lists it as failed, and running it again retries it)."""
    from antiflock_agents.errors import ProtocolError
    from antiflock_agents.wire import decode_json
    from sim_world.recording import read_regular

    try:
        s = decode_json(read_regular(run_dir / "summary.json", MAX_SUMMARY), "summary.json", MAX_SUMMARY,
                        nonfinite=True)
    except OSError as exc:
        return f"summary.json: {exc.strerror}"
    except ProtocolError as exc:
        return f"summary.json damaged: {exc.reason}"
    if not isinstance(s, dict) or s.get("finished") is not True:
        return "no finished summary.json"
    if s.get("complete") is not True:
        why = s.get("incomplete_because")
        why = "; ".join(str(w)[:120] for w in why[:3]) if isinstance(why, list) and why else "complete is not true"
        return f"the run is not complete ({str(s.get('end_reason'))[:40]}): {why}"
    bad = next((k for k in ROW_KEYS if s.get(k) is not None and not finite_number(s[k])), None) \
        or next((k for k in TICK_LISTS
                 if not (isinstance(s.get(k, []), list) and all(map(finite_number, s.get(k, []))))), None)
    if bad is not None:  # the world writes numbers (or null) there: anything else was written by somebody else
        return f"summary.json damaged: {bad} is not {'a list of numbers' if bad in TICK_LISTS else 'a number'}"
    try:
        m = read_csv(run_dir / "metrics.csv")
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        return f"metrics.csv: {' '.join(str(exc).split())[:100]}"
    if not all(k in m and m[k].size and np.isfinite(m[k]).all() for k in ("t", "coverage")) \
            or "instantaneous" not in m or m["instantaneous"].size != m["t"].size:
        return "metrics.csv damaged: not a run's table"
    return s, m


_DIGESTS: dict[tuple[str, int, int], str] = {}


def _spec_digest(job: Job) -> str:
    """SHA-256 of the mission a job's scenario resolves to (a job shipped to a cluster's
    worker carries it resolved: the same digest), "" when it cannot be read."""
    import hashlib

    def digest(spec: MissionSpec) -> str:
        return hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True, default=str).encode()).hexdigest()

    if job.spec is not None:
        return digest(job.spec)
    try:
        st = Path(job.scenario).stat()
        key = (job.scenario, st.st_mtime_ns, st.st_size)
        if key not in _DIGESTS:
            if len(_DIGESTS) > 4096:
                _DIGESTS.clear()
            _DIGESTS[key] = digest(load_scenario(job.scenario).spec)
        return _DIGESTS[key]
    except (OSError, ScenarioError):
        return ""


def _job_record(job: Job) -> dict[str, Any]:
    """What ``job.json`` says of the job that made a run directory: a finished run is kept
    for a job only if this is the same (the scenario's bytes included: an edited file, or
    another file of the same name, is another job)."""
    return {"group": job.group, "scenario": job.scenario, "scenario_sha256": _spec_digest(job),
            "overrides": [[k, v] for k, v in job.overrides if not isinstance(v, (list, tuple))],
            "seed": job.seed, "engine": job.engine}


def job_row(job: Job, run_dir: Path) -> dict[str, Any]:
    """The results row of one run: what it was, ``status`` (``ok`` or ``failed``), and its
    metrics — or, for a failed run, ``failure`` (the reason), ``failure_log`` and no metrics."""
    row: dict[str, Any] = {"group": job.group, "seed": job.seed, "engine": job.engine, "run": job.run_id}
    row.update({k: v for k, v in job.overrides if not isinstance(v, (list, tuple))})
    bad = failure(run_dir)
    result = run_result(run_dir) if bad is None else None
    if isinstance(result, str):  # not carried out (the sweep was interrupted before it), or not a result
        bad = {"reason": result, "log": ""}
    row.update(status="ok" if bad is None else "failed", failure=bad["reason"] if bad else "",
               failure_log=bad["log"] if bad else "")
    metrics = [*ROW_KEYS, "instantaneous_mean", *(f"ac_{t:g}s" for t in job.coverage_at)]
    if bad is not None or result is None or isinstance(result, str):
        return row | dict.fromkeys(metrics)
    s, m = result
    for k in ROW_KEYS:
        row[k] = s.get(k)
    row["instantaneous_mean"] = float(np.mean(m["instantaneous"])) if m["instantaneous"].size else None
    row.update(_coverage_at(m, job.coverage_at))
    return row


FAILED = "failed.json"
RUN_DIR_MAX = 255  # bytes of one run directory's name (a file name's limit)
MAX_SEEDS = LIMITS["seeds"]  # seeds of one experiment, as --seeds allows
MAX_JOBS = 100_000  # runs of one experiment file (scenarios × grid points × seeds)
FAILURE_LOG = "failure.log"


def _done(run_dir: Path, job: Job | None = None) -> bool:
    """The run finished, complete, and did not fail after that; with ``job``, it was also made
    by that job (its ``job.json``)."""
    if (run_dir / FAILED).exists() or isinstance(run_result(run_dir), str):
        return False
    if job is None:
        return True
    try:
        return bool(json.loads((run_dir / "job.json").read_text()) == _job_record(job))
    except (OSError, ValueError, RecursionError):
        return False


def run_job(job: Job, root: str) -> str:
    """Run one job into ``root/runs/<id>``; returns that directory. Raises what the run
    raises, and :class:`RunError` when the run did not complete (see :func:`run_result`)."""
    from sim_world.engine import InprocEngine

    from .launcher import run_distributed

    run_dir = Path(root) / "runs" / job.run_id
    if _done(run_dir, job):
        return str(run_dir)
    with contextlib.suppress(OSError):
        (run_dir / "job.json").unlink()  # not this job's any more, whatever the run does
    spec = job_spec(job)
    if job.engine == "inproc":
        InprocEngine(spec, out=run_dir).run()
    else:
        run_distributed(spec, run_dir)
    result = run_result(run_dir)
    if isinstance(result, str):
        raise RunError(result)
    (run_dir / "job.json").write_text(json.dumps(_job_record(job)))
    return str(run_dir)


@dataclass(frozen=True, slots=True)
class Outcome:
    """How one attempt at a job ended: ``reason`` (one line) and ``detail`` (the traceback)
    are empty when it succeeded."""

    run_id: str
    reason: str = ""
    detail: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason


def one_line(exc: BaseException, limit: int = 300) -> str:
    """An exception as one bounded line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    line = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
    return line if len(line) <= limit else line[: limit - 1] + "…"


def attempt(job: Job, root: str) -> Outcome:
    """Run one job; an error of the run becomes a failed :class:`Outcome` (the sweep goes on).
    Top-level: the process pool and the cluster's workers call it. Ctrl-C is not caught."""
    try:
        run_job(job, root)
    except Exception as exc:  # any failure of one run is that run's, recorded, not the sweep's
        return Outcome(job.run_id, one_line(exc), traceback.format_exc())
    return Outcome(job.run_id)


def record(run_dir: Path, outcome: Outcome) -> None:
    """Write a failed attempt's ``failed.json`` (the reason, the log's path) and its log
    (``failure.log``: the traceback) into the run directory."""
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / FAILURE_LOG
    log.write_text(outcome.detail or outcome.reason + "\n")
    write_json_atomic(run_dir / FAILED, {"run": outcome.run_id, "reason": outcome.reason, "log": str(log),
                                         "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})


def failure(run_dir: Path) -> dict[str, Any] | None:
    """The ``failed.json`` of a run directory, if the run failed (a damaged one still says so)."""
    try:
        raw = (run_dir / FAILED).read_text()
    except OSError:
        return None
    try:
        info = json.loads(raw)
    except ValueError:
        info = None
    if not isinstance(info, dict):
        return {"reason": "failed.json is damaged", "log": str(run_dir / FAILURE_LOG)}
    return {"reason": str(info.get("reason", ""))[:300], "log": str(info.get("log", run_dir / FAILURE_LOG))}


def _clear(run_dir: Path) -> None:
    """A run about to be attempted again: its earlier failure is no longer its record."""
    for name in (FAILED, FAILURE_LOG):
        with contextlib.suppress(OSError):  # absent (or no directory yet)
            (run_dir / name).unlink()


class SweepFailed(RunError):
    """Some runs of an experiment failed (the others were carried out); rerun to retry them."""

    def __init__(self, failed: Sequence[dict[str, Any]], total: int) -> None:
        self.failed = list(failed)
        lines = [f"  {r['run']}: {r['failure']} (log: {r['failure_log']})" for r in self.failed]
        super().__init__(f"{len(self.failed)} of {total} runs failed; run the same command again to retry "
                         f"them (the others are kept):\n" + "\n".join(lines))


def failures(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("status") == "failed"]


def raise_failures(rows: Sequence[dict[str, Any]]) -> None:
    """:class:`SweepFailed` if any row is of a failed run."""
    bad = failures(rows)
    if bad:
        raise SweepFailed(bad, len(rows))


def _pool(workers: int) -> cf.ProcessPoolExecutor:
    # spawn, never fork: a forked child of a process with Zenoh threads can hang
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def _run_local(jobs: Sequence[Job], root: Path, workers: int, done: Callable[[Outcome], None]) -> None:
    """Every job here, at most ``workers`` at a time (in this process when 1)."""
    if workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            done(attempt(j, str(root)))
        return
    pool = _pool(min(workers, len(jobs)))
    try:
        futs = {pool.submit(attempt, j, str(root)): j for j in jobs}
        for f in cf.as_completed(futs):
            try:
                out = f.result()
            except Exception as exc:  # the pool itself failed (a worker process died): this run's failure
                out = Outcome(futs[f].run_id, one_line(exc), "".join(traceback.format_exception(exc)))
            done(out)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def run_jobs(jobs: Sequence[Job], root: Path, workers: int | None, label: str = "runs", *,
             distributed_workers: int = 1, cluster: str | None = None) -> list[dict[str, Any]]:
    """Run every job not finished yet, and return one row per job (failed runs included:
    ``status`` is ``failed``, ``failure`` says why). A failed run does not stop the others.

    Locally: at most ``workers`` single-process runs at a time, then the distributed runs
    ``distributed_workers`` at a time (each is already N + 2 processes). ``cluster``: a Dask
    scheduler's address (``tcp://HOST:PORT``): every run goes there, at most ``workers`` at a
    time (None: as many as the cluster takes), and comes back as files (deploy/cluster.py)."""
    root.mkdir(parents=True, exist_ok=True)
    todo = [j for j in jobs if not _done(root / "runs" / j.run_id, j)]
    for j in todo:
        _clear(root / "runs" / j.run_id)
    progress = bar(len(jobs), label, initial=len(jobs) - len(todo))
    failed = 0

    def done(out: Outcome) -> None:
        nonlocal failed
        if not out.ok:
            failed += 1
            run_dir = root / "runs" / out.run_id
            try:
                record(run_dir, out)
                where = f"log: {run_dir / FAILURE_LOG}"
            except OSError as exc:  # the run directory itself is the trouble: its row still says failed
                where = f"not recorded: {one_line(exc)}"
            note(progress, f"{label}: {out.run_id} failed: {out.reason} ({where})")
            progress.set_postfix_str(f"{failed} failed", refresh=False)
        progress.update(1)

    try:
        if cluster is not None:
            from .cluster import run_on_cluster

            if todo:  # nothing left to do needs no cluster
                run_on_cluster(todo, root, cluster, workers, done)
        else:
            _run_local([j for j in todo if j.engine == "inproc"], root, workers or 1, done)
            _run_local([j for j in todo if j.engine != "inproc"], root, distributed_workers, done)
    finally:
        progress.close()
    return [job_row(j, root / "runs" / j.run_id) for j in jobs]


def write_rows(rows: Sequence[dict[str, Any]], path: Path) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def mean_curves(root: Path, jobs: Sequence[Job], t_max: float,
                step: float = 1.0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The common time grid, and the mean AC(t) per group on it (a finished run holds its last
    value; failed runs are left out)."""
    grid = np.arange(0.0, t_max + 1e-9, step)
    curves: dict[str, list[np.ndarray]] = {}
    for j in jobs:
        result = run_result(root / "runs" / j.run_id)
        if isinstance(result, str) or (root / "runs" / j.run_id / FAILED).exists():
            continue
        m = result[1]
        curves.setdefault(j.group, []).append(np.interp(grid, m["t"], m["coverage"]))
    return grid, {g: np.mean(c, axis=0) for g, c in curves.items()}


def run_experiment(exp: ExperimentSpec, out: Path, workers: int | None = None,
                   cluster: str | None = None) -> tuple[list[dict[str, Any]], list[str]]:
    """Run (or resume) an experiment into ``out``: results.csv, coverage.png; returns the rows
    and a line per grid point (runs, failed runs, how many reached 99 %, mean t99 with its 95 %
    interval; :func:`raise_failures` lists the failed runs). ``workers``: runs at a time
    (default: the file's ``workers``; on a cluster without either, as many as it takes),
    distributed runs too when the file's engine is zenoh."""
    from .plots import plot_coverage_curves

    if workers is None and (cluster is None or exp.workers_set):
        workers = exp.workers
    rows = run_jobs(exp.jobs, out, workers, label=exp.name, distributed_workers=workers or 1, cluster=cluster)
    write_rows(rows, out / "results.csv")
    ok = [r for r in rows if r["status"] == "ok"]
    if ok:
        t, curves = mean_curves(out, exp.jobs, max(r["sim_time_s"] for r in ok))
        plot_coverage_curves(out / "coverage.png", f"{exp.name}: mean cumulative coverage", t, curves)
    lines = []
    for g in dict.fromkeys(r["group"] for r in rows):
        sel = [r for r in rows if r["group"] == g]
        t99 = [r["t99_s"] for r in sel if r["t99_s"] is not None]
        bad = len(failures(sel))
        ci = f" (95 % CI, Student's t, n = {len(t99)})" if t99 else ""
        lines.append(f"{g}: {len(sel)} runs{f' ({bad} failed)' if bad else ''}, {len(t99)} reached 99 %, "
                     f"mean t99 {fmt_ci(t99, 1, ' s')}{ci}")
    return rows, lines


def _repeated(values: Sequence[Any]) -> Any:
    """A value listed twice (numbers compared as numbers: 3 and 3.0 are one), or None."""
    seen: set[str] = set()
    for v in values:
        key = repr(float(v)) if type(v) in (int, float) else json.dumps(v, sort_keys=True, default=str)
        if key in seen:
            return v
        seen.add(key)
    return None


def load_experiment(path: str | Path) -> ExperimentSpec:
    path = Path(path)
    raw = read_toml(path)
    problems: list[tuple[str, str]] = []
    allowed = {"name", "engine", "workers", "seeds", "scenarios", "coverage_at", "grid"}
    problems += [(k, f"unknown key (allowed: {', '.join(sorted(allowed))})") for k in raw if k not in allowed]
    engine = raw.get("engine", "inproc")
    if engine not in ("inproc", "zenoh"):
        problems.append(("engine", f"must be inproc or zenoh, got {engine!r}"))
    seeds_raw = raw.get("seeds", 3)
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool) and 1 <= seeds_raw <= MAX_SEEDS:
        seeds = list(range(1, seeds_raw + 1))
    elif (isinstance(seeds_raw, list) and 0 < len(seeds_raw) <= MAX_SEEDS
          and all(type(s) is int and 0 <= s <= LIMITS["seed"] for s in seeds_raw)):
        seeds = list(seeds_raw)
    else:
        problems.append(("seeds", f"must be a count in [1, {MAX_SEEDS}] or a list of at most {MAX_SEEDS} seeds "
                                  f"in [0, 2**63], got {seeds_raw!r:.40}"))
        seeds = []
    scen = raw.get("scenarios", [])
    base_dir = path.parent
    paths: list[str] = []
    if not isinstance(scen, list) or not scen:
        problems.append(("scenarios", "must list at least one scenario file"))
    else:
        for i, s in enumerate(scen):
            p = Path(s) if Path(s).is_absolute() or Path(s).exists() else base_dir / s
            try:
                load_scenario(p)
                paths.append(str(p))
            except ScenarioError as exc:
                problems += [(f"scenarios[{i}] ({k})", why) for k, why in exc.problems]
    grid = raw.get("grid", {})
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        problems.append(("grid", "must be a table of key = [values…]"))
        grid = {}
    for k in grid:
        try:
            canonical(k)
        except ConfigError as exc:
            problems.append((f"grid.{k}", exc.reason))
    cov_at = raw.get("coverage_at", [])
    if not isinstance(cov_at, list) or not all(isinstance(t, (int, float)) for t in cov_at):
        problems.append(("coverage_at", "must be a list of times in seconds"))
        cov_at = []
    workers = raw.get("workers", 2 if engine == "inproc" else 1)
    if type(workers) is not int or workers < 1:
        problems.append(("workers", f"must be an integer >= 1, got {workers!r}"))
    name = raw.get("name", path.stem)
    if why := name_problem(name):  # it names the output directory: one path component, as a scenario's
        problems.append(("name", why))
    points = math.prod(len(v) for v in grid.values()) if grid else 1
    if len(paths) * points * max(len(seeds), 1) > MAX_JOBS:
        problems.append(("grid", f"{len(paths)} scenario(s) × {points} grid points × {len(seeds)} seeds is more "
                                 f"than {MAX_JOBS} runs"))
    else:  # what would be one run twice, each found in one pass
        for key, values in [("seeds", seeds), ("scenarios", paths), *((f"grid.{k}", v) for k, v in grid.items())]:
            twice = _repeated(values)
            if twice is not None:
                problems.append((key, f"lists {str(twice)[:40]} twice (the two would be one run)"))
    if problems:
        raise ScenarioError(str(path), problems)
    jobs = []
    keys = list(grid)
    for scen_path in paths:
        base = load_scenario(scen_path).spec  # once per file
        for values in itertools.product(*(grid[k] for k in keys)) if keys else [()]:
            overrides = tuple(zip(keys, values, strict=True))
            label = Path(scen_path).stem + "".join(f"__{k}={v}" for k, v in overrides)
            try:  # validate the combination once, before anything runs
                apply_overrides(base, overrides)
            except ConfigError as exc:
                raise ScenarioError(str(path), [(f"grid ({label})", str(exc))]) from None
            for seed in seeds:
                jobs.append(Job(label, scen_path, overrides, seed, engine, coverage_at=tuple(cov_at)))
    first: dict[str, Job] = {}
    for j in jobs:  # two jobs in one run directory would be one run, reported twice
        if len(j.run_id.encode()) > RUN_DIR_MAX:
            raise ScenarioError(str(path), [("grid" if j.overrides else "scenarios",
                                             f"the run directory {j.run_id[:60]!r}… is {len(j.run_id.encode())} bytes, "
                                             f"more than a file name holds ({RUN_DIR_MAX}): shorten the scenario "
                                             f"file's name or the grid's values")])
        other = first.setdefault(j.run_id, j)
        if other is not j:
            what = (("scenarios", f"{other.scenario} and {j.scenario} have one name: rename one")
                    if other.scenario != j.scenario else
                    ("grid", f"the grid points {other.group!r:.60} and {j.group!r:.60} give one name"))
            raise ScenarioError(str(path), [(what[0], f"{what[1]} (they would share the run directory "
                                                      f"{j.run_id:.80})")])
    return ExperimentSpec(name, tuple(jobs), int(workers), str(path), dict(grid), "workers" in raw)
