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
experiment resumes where it stopped. ``OUT/results.csv`` has one row per run and
``OUT/coverage.png`` the mean AC(t) per grid point.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import itertools
import json
import multiprocessing
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.errors import ConfigError
from antiflock_agents.mission import MissionSpec
from sim_world.recording import read_csv

from .scenario import ScenarioError, load_scenario, read_toml
from .settings import apply_settings, canonical

__all__ = ["ExperimentSpec", "Job", "apply_overrides", "job_row", "load_experiment", "mean_curves", "run_experiment",
           "run_jobs"]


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


def job_row(job: Job, run_dir: Path) -> dict[str, Any]:
    s = json.loads((run_dir / "summary.json").read_text())
    m = read_csv(run_dir / "metrics.csv")
    row: dict[str, Any] = {"group": job.group, "seed": job.seed, "engine": job.engine, "run": job.run_id}
    row.update({k: v for k, v in job.overrides if not isinstance(v, (list, tuple))})
    for k in ("uavs", "ticks", "sim_time_s", "wall_s", "coverage_final", "t90_s", "t95_s", "t99_s",
              "t95_free_s", "t99_free_s", "out_of_area_s", "min_separation_m", "separation_violations",
              "obstacle_intrusions",
              "time_in_obstacles_s", "messages_sent", "messages_delivered", "messages_dropped", "bytes_per_uav_s",
              "uavs_failed"):
        row[k] = s.get(k)
    row["instantaneous_mean"] = float(np.mean(m["instantaneous"])) if m["instantaneous"].size else None
    row.update(_coverage_at(m, job.coverage_at))
    return row


def _done(run_dir: Path) -> bool:
    try:
        return bool(json.loads((run_dir / "summary.json").read_text()).get("finished"))
    except (OSError, ValueError):
        return False


def run_job(job: Job, root: str) -> str:
    """Run one job into ``root/runs/<id>``; returns that directory. Top-level for the pool."""
    from sim_world.engine import InprocEngine

    from .launcher import run_distributed

    run_dir = Path(root) / "runs" / job.run_id
    if _done(run_dir):
        return str(run_dir)
    spec = job_spec(job)
    if job.engine == "inproc":
        InprocEngine(spec, out=run_dir).run()
    else:
        run_distributed(spec, run_dir)
    (run_dir / "job.json").write_text(json.dumps({"group": job.group, "scenario": job.scenario,
                                                  "overrides": [[k, v] for k, v in job.overrides
                                                                if not isinstance(v, (list, tuple))],
                                                  "seed": job.seed, "engine": job.engine}))
    return str(run_dir)


class _Bar:
    def __init__(self, total: int, label: str) -> None:
        self.total, self.label, self.n = total, label, 0
        self.tty = sys.stderr.isatty()
        self.show()

    def step(self) -> None:
        self.n += 1
        self.show()

    def show(self) -> None:
        width = 30
        filled = int(width * self.n / max(self.total, 1))
        line = f"{self.label} [{'#' * filled}{'.' * (width - filled)}] {self.n}/{self.total}"
        if self.tty:
            sys.stderr.write("\r" + line)
            if self.n == self.total:
                sys.stderr.write("\n")
        elif self.n == self.total or self.n % max(1, self.total // 10) == 0:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def run_jobs(jobs: Sequence[Job], root: Path, workers: int, label: str = "runs") -> list[dict[str, Any]]:
    """Run every job (skipping finished ones) with at most ``workers`` in parallel; returns rows."""
    root.mkdir(parents=True, exist_ok=True)
    todo = [j for j in jobs if not _done(root / "runs" / j.run_id)]
    bar = _Bar(len(jobs), label)
    bar.n = len(jobs) - len(todo)
    bar.show()
    inproc = [j for j in todo if j.engine == "inproc"]
    distributed = [j for j in todo if j.engine != "inproc"]
    if inproc:
        if workers <= 1:
            for j in inproc:
                run_job(j, str(root))
                bar.step()
        else:
            # spawn, never fork: a forked child of a process with Zenoh threads can hang
            ctx = multiprocessing.get_context("spawn")
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futs = [pool.submit(run_job, j, str(root)) for j in inproc]
                for f in cf.as_completed(futs):
                    f.result()
                    bar.step()
    for j in distributed:  # each distributed run is already N + 2 processes: one at a time
        run_job(j, str(root))
        bar.step()
    rows = [job_row(j, root / "runs" / j.run_id) for j in jobs]
    return rows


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
    """The common time grid, and the mean AC(t) per group on it (a finished run holds its last value)."""
    grid = np.arange(0.0, t_max + 1e-9, step)
    curves: dict[str, list[np.ndarray]] = {}
    for j in jobs:
        m = read_csv(root / "runs" / j.run_id / "metrics.csv")
        curves.setdefault(j.group, []).append(np.interp(grid, m["t"], m["coverage"]))
    return grid, {g: np.mean(c, axis=0) for g, c in curves.items()}


def run_experiment(exp: ExperimentSpec, out: Path, workers: int) -> tuple[list[dict[str, Any]], list[str]]:
    """Run (or resume) an experiment into ``out``: results.csv, coverage.png; returns the rows
    and a line per grid point (runs, how many reached 99 %, mean t99)."""
    from .plots import plot_coverage_curves

    rows = run_jobs(exp.jobs, out, workers, label=exp.name)
    write_rows(rows, out / "results.csv")
    t, curves = mean_curves(out, exp.jobs, max(r["sim_time_s"] for r in rows))
    plot_coverage_curves(out / "coverage.png", f"{exp.name}: mean cumulative coverage", t, curves)
    lines = []
    for g in dict.fromkeys(r["group"] for r in rows):
        sel = [r for r in rows if r["group"] == g]
        t99 = [r["t99_s"] for r in sel if r["t99_s"] is not None]
        mean = f"{sum(t99) / len(t99):.1f} s" if t99 else "—"
        lines.append(f"{g}: {len(sel)} runs, {len(t99)} reached 99 %, mean t99 {mean}")
    return rows, lines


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
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool) and seeds_raw >= 1:
        seeds = list(range(1, seeds_raw + 1))
    elif isinstance(seeds_raw, list) and seeds_raw and all(type(s) is int and s >= 0 for s in seeds_raw):
        seeds = list(seeds_raw)
    else:
        problems.append(("seeds", f"must be a count >= 1 or a list of seeds >= 0, got {seeds_raw!r}"))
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
    if problems:
        raise ScenarioError(str(path), problems)
    jobs = []
    keys = list(grid)
    for scen_path in paths:
        for values in itertools.product(*(grid[k] for k in keys)) if keys else [()]:
            overrides = tuple(zip(keys, values, strict=True))
            label = Path(scen_path).stem + "".join(f"__{k}={v}" for k, v in overrides)
            try:  # validate the combination once, before anything runs
                apply_overrides(load_scenario(scen_path).spec, overrides)
            except ConfigError as exc:
                raise ScenarioError(str(path), [(f"grid ({label})", str(exc))]) from None
            for seed in seeds:
                jobs.append(Job(label, scen_path, overrides, seed, engine, coverage_at=tuple(cov_at)))
    return ExperimentSpec(str(raw.get("name", path.stem)), tuple(jobs), int(workers), str(path), dict(grid))
