"""``antiflock experiment paper`` and ``safety``: the paper's experiments and the safety
study, from the same machinery as any experiment (the communication study, ``comms``, is
deploy/comms_study.py).

Each writes a Markdown report with PNG figures into ``--out`` (the runs themselves go to
``OUT/runs/``, resumable). The paper's published values are printed beside ours; where
the paper gives only a figure without numbers, its claim is stated in words. Means come with
their 95 % confidence intervals and the number of runs, comparisons with Welch's t-test
(deploy/stats.py). If a run fails, the report is not written: the command lists the failed
runs, and running it again retries them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.geometry import Obstacle
from antiflock_agents.mission import PAPER_OBSTACLES, Event, MissionSpec
from antiflock_agents.params import Params

from .experiment import Job, mean_curves, raise_failures, run_jobs, write_rows
from .plots import _draw_obstacles, figure, plot_run
from .stats import METHOD, compare, covers, fmt_ci, mean_ci

__all__ = ["paper_report", "safety_report", "same_trajectory", "shared_starts"]

SIZES = (2, 3, 5, 8, 10, 15, 20)
BASE = MissionSpec(duration_s=2400.0, name="paper")


def _jobs(group: str, spec: MissionSpec, seeds: Sequence[int], engine: str = "inproc",
          coverage_at: tuple[float, ...] = ()) -> list[Job]:
    return [Job(group, "", (), s, engine, spec, coverage_at) for s in seeds]


def _vals(rows: list[dict[str, Any]], group: str, key: str, scale: float = 1.0) -> list[float]:
    """The values of ``key`` over the runs of ``group`` that have one (× ``scale``)."""
    return [scale * float(r[key]) for r in rows if r["group"] == group and r.get(key) is not None]


def _mean(rows: list[dict[str, Any]], group: str, key: str) -> float | None:
    vals = _vals(rows, group, key)
    return float(np.mean(vals)) if vals else None


def _ci(rows: list[dict[str, Any]], group: str, key: str, nd: int = 1, unit: str = "", scale: float = 1.0,
        n: bool = False) -> str:
    """``mean ± 95 % half-width`` of ``key`` over ``group`` (with ``(n = …)`` if asked)."""
    vals = _vals(rows, group, key, scale)
    return fmt_ci(vals, nd, unit) + (f" (n = {len(vals)})" if n else "")


def _count(rows: list[dict[str, Any]], group: str, key: str) -> tuple[int, int]:
    sel = [r for r in rows if r["group"] == group]
    return sum(1 for r in sel if r.get(key) is not None), len(sel)


def _fmt(v: float | None, unit: str = "", nd: int = 1) -> str:
    return "—" if v is None else f"{v:.{nd}f}{unit}"


def paper_report(out: Path, *, seeds: int = 10, table1_runs: int = 50, workers: int | None = 2,
                 distributed: bool = True, cluster: str | None = None, sizes: Sequence[int] = SIZES,
                 duration_s: float = 2400.0, obstacles_s: float = 320.0,
                 failure_times: tuple[float, float] = (60.0, 140.0)) -> Path:
    """The paper's experiments beside its published values. ``sizes``, ``duration_s`` (the
    missions), ``obstacles_s`` (the §4.3 runs) and ``failure_times`` (the two kills of §4.4)
    are the paper's by default; smaller ones make a quick check of the report itself."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    base = replace(BASE, duration_s=duration_s)
    jobs: list[Job] = []
    for n in sizes:
        jobs += _jobs(f"antiflock-n{n}", replace(base, uavs=n), S)
    jobs += _jobs("random-n5", replace(base, policies=("random",)), S)
    # Table 1, with boundary processing: the 5-UAV runs above and more seeds
    jobs += _jobs("antiflock-n5", replace(base, uavs=5), range(seeds + 1 if 5 in sizes else 1, table1_runs + 1))
    jobs += _jobs("no-boundary-n5", replace(base, params=Params(boundary=False)), range(1, table1_runs + 1))
    ac_key = f"ac_{obstacles_s:g}s"
    jobs += _jobs("obstacles-n5", replace(base, obstacles=PAPER_OBSTACLES, duration_s=obstacles_s,
                                          stop_coverage=None), S, coverage_at=(obstacles_s,))
    failures = replace(base, events=(Event(failure_times[0], "kill", uav=0), Event(failure_times[1], "kill", uav=2)))
    jobs += _jobs("failures-n5", failures, [1])
    if distributed:
        jobs += _jobs("antiflock-n5", replace(base, uavs=5), [1, 2, 3], engine="zenoh")
        jobs += _jobs("failures-n5", failures, [1], engine="zenoh")
    rows = run_jobs(jobs, out, workers, label="paper", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    inproc = [r for r in rows if r["engine"] == "inproc"]
    figs = out / "figures"
    figs.mkdir(exist_ok=True)

    # Fig. 2 and Fig. 5: mean AC(t)
    t_end = min(1200.0, duration_s)
    t, curves = mean_curves(out, [j for j in jobs if j.engine == "inproc"], t_end)
    fig, ax = figure(figsize=(7, 4.2))
    for n in sizes:
        ax.plot(t, 100 * curves[f"antiflock-n{n}"], label=f"N = {n}")
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), xlim=(0, t_end),
           title=f"Fig. 2: mean cumulative coverage, {seeds} seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig2_coverage_vs_n.png", dpi=110)
    fig, ax = figure(figsize=(7, 4.2))
    ax.plot(t, 100 * curves["antiflock-n5"], label="anti-flocking")
    ax.plot(t, 100 * curves["random-n5"], label="random search")
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), xlim=(0, t_end),
           title="Fig. 5: anti-flocking vs random search, 5 UAVs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig5_antiflock_vs_random.png", dpi=110)

    # Fig. 3 and Fig. 4: instantaneous coverage and task time against N (seeds 1…seeds)
    sub = [r for r in inproc if r["seed"] <= seeds]
    inst = [_mean(sub, f"antiflock-n{n}", "instantaneous_mean") for n in sizes]
    task = [mean_ci(_vals(sub, f"antiflock-n{n}", "t99_s")) for n in sizes]
    pct = np.array([100 * (v or 0) for v in inst])
    slope, icept = np.polyfit(sizes, pct, 1)
    pred = slope * np.array(sizes) + icept
    r2 = 1 - np.sum((pct - pred) ** 2) / np.sum((pct - np.mean(pct)) ** 2)
    fig, ax = figure(figsize=(6, 4))
    ax.errorbar(sizes, pct, yerr=[_half(mean_ci(_vals(sub, f"antiflock-n{n}", "instantaneous_mean", 100)))
                                  for n in sizes], fmt="o", capsize=3, label="ours (mean over the mission, 95 % CI)")
    ax.plot(sizes, pred, "-", label=f"fit {slope:.2f}·N + {icept:.2f} (R² = {r2:.3f})")
    ax.set(xlabel="N", ylabel="instantaneous coverage (%)", title="Fig. 3: instantaneous coverage against N")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig3_instantaneous_vs_n.png", dpi=110)
    fig, ax = figure(figsize=(6, 4))
    ax.errorbar(sizes, [m[0] if m else np.nan for m in task], yerr=[_half(m) for m in task], fmt="o-", capsize=3)
    ax.set(xlabel="N", ylabel="mean time to 99 % (s; 95 % CI)", title="Fig. 4: task time against N")
    fig.tight_layout()
    fig.savefig(figs / "fig4_task_time_vs_n.png", dpi=110)

    # §4.4: trajectories and per-UAV maps of the failure run (Figs. 8-9)
    fail_dir = out / "runs" / Job("failures-n5", "", (), 1, "inproc").run_id
    plot_run(fail_dir)
    _per_uav_maps(fail_dir, figs / "fig9_failure_maps.png")
    (figs / "fig8_failure_trajectories.png").write_bytes((fail_dir / "trajectories.png").read_bytes())

    # tables
    t1_with = _vals(inproc, "antiflock-n5", "out_of_area_s")
    t1_without = _vals(inproc, "no-boundary-n5", "out_of_area_s")
    obst = [r for r in inproc if r["group"] == "obstacles-n5"]
    ac = _vals(obst, "obstacles-n5", ac_key, 100)
    entries = [int(r["obstacle_intrusions"]) for r in obst]
    reached = {n: _count(sub, f"antiflock-n{n}", "t99_s") for n in sizes}
    fail = next(r for r in inproc if r["group"] == "failures-n5")
    fail_events = [json.loads(x) for x in (fail_dir / "events.jsonl").read_text().splitlines()]
    kills = [(e["uav"], e["tick"], e["t"]) for e in fail_events if e["event"] == "uav_failed"]
    dist_rows = [r for r in rows if r["engine"] == "zenoh"]
    af, rnd = _vals(inproc, "antiflock-n5", "t99_s"), _vals(inproc, "random-n5", "t99_s")
    wall = time.perf_counter() - t0

    L: list[str] = []
    L += ["# The paper, reproduced", "",
          f"`antiflock experiment paper` — {len(jobs)} runs ({len(dist_rows)} on the distributed engine); the runs "
          f"took {sum(r['wall_s'] or 0 for r in rows) / 60:.1f} min of wall time between them ({workers or 'all'} in "
          f"parallel), this invocation {wall / 60:.1f} min (runs already on disk are reused). Engine: the "
          "single-process engine (`inproc`) unless stated; it runs the very agent code of the distributed "
          "engine, which gives identical trajectories in lockstep with the ideal radio (last section). Seeds "
          f"1…{seeds} unless stated; 2 km × 2 km, the paper's parameters (docs/algorithm.md).", "",
          METHOD + " Where the paper publishes a number, the table says whether it lies inside our interval.", ""]
    L += ["## Summary against the paper", "",
          "| experiment | paper | ours |", "|---|---|---|",
          "| Fig. 2: AC(t) reaches > 99 % for every swarm size | all sizes | "
          + ", ".join(f"N={n}: {a}/{b}" for n, (a, b) in reached.items())
          + f" runs reach 99 % within {duration_s:g} s |",
          f"| Fig. 3: instantaneous coverage grows linearly with N | linear | slope {slope:.2f} %/UAV, "
          f"R² = {r2:.3f} |",
          "| Fig. 4: task time falls with N and flattens | qualitative | mean t99: "
          + ", ".join(f"N={n}: {_ci(sub, f'antiflock-n{n}', 't99_s', 0, ' s')}" for n in sizes) + " |",
          "| Fig. 5: anti-flocking beats random search (5 UAVs) | qualitative | "
          f"t99 {fmt_ci(af, 0, ' s')} (n = {len(af)}) vs {fmt_ci(rnd, 0, ' s')} (random reaches 99 % in "
          f"{_count(inproc, 'random-n5', 't99_s')[0]}/{seeds} runs); Welch: {compare(af, rnd, 0, ' s')} |",
          f"| Table 1: out-of-area time without boundary processing | 77.55 s | {fmt_ci(t1_without, 2, ' s')} "
          f"(n = {len(t1_without)}); 77.55 s {covers(t1_without, 77.55)} |",
          f"| Table 1: with boundary processing | 12.16 s | {fmt_ci(t1_with, 2, ' s')} (n = {len(t1_with)}); "
          f"12.16 s {covers(t1_with, 12.16)} |",
          "| Table 1: boundary processing cuts the out-of-area time | 77.55 → 12.16 s | with − without: "
          f"{compare(t1_with, t1_without, 2, ' s')} |",
          f"| §4.3: AC at {obstacles_s:g} s with three obstacles | 95.36 % | {fmt_ci(ac, 2, ' %')} (n = {len(ac)})"
          f"{'; 95.36 % ' + covers(ac, 95.36) if obstacles_s == 320.0 else ''} |",
          f"| §4.3: collisions with obstacles | none | **{sum(entries)} obstacle entries** in {len(obst)} runs "
          f"({', '.join(map(str, entries))}; per run {fmt_ci(entries, 1)}) |",
          f"| §4.4: mission completes with U1 failing at {failure_times[0]:g} s and U3 at {failure_times[1]:g} s "
          f"| completes | t99 = {_fmt(fail['t99_s'], ' s', 1)} (one run); failures at "
          + ", ".join(f"UAV {u} tick {k} ({t:g} s)" for u, k, t in kills) + " |", ""]
    L += [f"Obstacle cells count in the area and can never be covered (max. reachable AC = "
          f"{100 * _coverable_fraction():.1f} %). The paper "
          "claims no collision; under its own rules targets inside or behind an obstacle pull UAVs in and the "
          "turn-rate limit keeps them from pulling out in time — we count every entry.", ""]
    L += ["## Figures", "",
          "![Fig. 2](figures/fig2_coverage_vs_n.png)", "", "![Fig. 3](figures/fig3_instantaneous_vs_n.png)", "",
          "![Fig. 4](figures/fig4_task_time_vs_n.png)", "", "![Fig. 5](figures/fig5_antiflock_vs_random.png)", "",
          f"§4.4, Figs. 8–9: UAV 0 (the paper's U1) fails at {failure_times[0]:g} s, UAV 2 (U3) at "
          f"{failure_times[1]:g} s:", "",
          "![Fig. 8](figures/fig8_failure_trajectories.png)", "", "![Fig. 9](figures/fig9_failure_maps.png)", ""]
    L += ["## Per swarm size", "", f"Seeds 1…{seeds}; each time is the mean ± 95 % CI over the runs that reached "
          "that level (the second column counts those that reached 99 %), the other columns over all runs.", "",
          "| N | runs reaching 99 % (n) | t90 (s) | t95 (s) | t99 (s) | instantaneous coverage (%) | "
          "out-of-area (s) |", "|---|---|---|---|---|---|---|"]
    for n in sizes:
        g = f"antiflock-n{n}"
        L.append(f"| {n} | {reached[n][0]}/{reached[n][1]} | {_ci(sub, g, 't90_s')} | {_ci(sub, g, 't95_s')} | "
                 f"{_ci(sub, g, 't99_s')} | {_ci(sub, g, 'instantaneous_mean', 2, '', 100)} | "
                 f"{_ci(sub, g, 'out_of_area_s')} |")
    if dist_rows:
        L += ["", "## Distributed engine against the single-process engine", "",
              "The same missions as real processes over Zenoh (router, world, one process per UAV, lockstep, ideal "
              "radio):", "", "| run | seed | t99 inproc (s) | t99 zenoh (s) | trajectories |", "|---|---|---|---|---|"]
        for r in dist_rows:
            twin = next(x for x in inproc if x["group"] == r["group"] and x["seed"] == r["seed"])
            a = (out / "runs" / twin["run"] / "trajectory.csv").read_bytes()
            b = (out / "runs" / r["run"] / "trajectory.csv").read_bytes()
            L.append(f"| {r['group']} | {r['seed']} | {_fmt(twin['t99_s'])} | {_fmt(r['t99_s'])} | "
                     f"{'identical' if a == b else 'DIFFERENT'} |")
    L += ["", f"All rows: `results.csv` ({len(rows)} runs)."]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report


def _half(m: tuple[float, float] | None) -> float:
    """An error bar: the interval's half-width (none for one value, or none at all)."""
    return m[1] if m is not None and np.isfinite(m[1]) else 0.0


def _per_uav_maps(run_dir: Path, path: Path) -> None:
    scen = json.loads((run_dir / "scenario.json").read_text())
    p = scen["params"]
    with np.load(run_dir / "maps.npz") as z:
        maps = {k: z[k] for k in z.files if k.startswith("uav")}
    keys = sorted(maps, key=lambda k: int(k[3:]))
    fig, axes = figure(1, len(keys), figsize=(3.2 * len(keys), 3.4))
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        m = maps[k].astype(float) * p["T"]
        m[m == 0] = np.nan
        ax.imshow(m, origin="lower", extent=(0, p["area_w"], 0, p["area_h"]), cmap="viridis",
                  vmin=0, vmax=np.nanmax([np.nanmax(v.astype(float)) * p["T"] for v in maps.values()]))
        _draw_obstacles(ax, scen.get("obstacles", []))
        ax.set_title(f"UAV {k[3:]}: {100 * np.isfinite(m).mean():.0f} % known")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("coverage maps of each UAV at the end (last-visit time)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _coverable_fraction(spec: MissionSpec | None = None) -> float:
    """The share of the grid's cells outside the obstacles (the most AC can reach); default:
    the paper's area with the three obstacles of §4.3."""
    from antiflock_agents.geometry import Grid
    from sim_world.metrics import GroundTruth

    spec = spec or MissionSpec(obstacles=PAPER_OBSTACLES)
    return float(GroundTruth(spec.params, Grid.from_params(spec.params), spec.obstacles, spec.uavs).max_coverage)


SAFETY_CASES = (("n5-obstacles", 5, True), ("n5", 5, False), ("n10", 10, False), ("n20", 20, False))


def safety_report(out: Path, *, seeds: int = 10, workers: int | None = 2, distributed: bool = True,
                  cluster: str | None = None, cases: Sequence[tuple[str, int, bool]] = SAFETY_CASES,
                  n_radio: int = 20, losses: Sequence[float] = (0.0, 0.3, 0.5, 0.7),
                  latencies_ms: Sequence[float] = (500.0, 1000.0, 2000.0), duration_s: float = 2400.0,
                  base: MissionSpec = BASE) -> Path:
    """``antiflock experiment safety``: faithful against safe from the same starts (5 UAVs with
    the §4.3 obstacles, 5/10/20 without), the safe runs with the ideal radio repeated on the
    distributed engine, and the safe policy at 20 UAVs against radio loss and latency (each
    against ``loss=0``, which ``losses`` must hold). The keyword arguments after ``cluster``
    (``base``: the mission) are the study's by default; smaller ones make a quick check of the
    report itself."""
    if 0.0 not in losses:
        raise ValueError("losses must include 0.0, the ideal radio the other radios are compared with")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    jobs: list[Job] = []
    for name, n, obst in cases:
        obstacles = PAPER_OBSTACLES if obst else ()
        case = replace(base, uavs=n, obstacles=obstacles, duration_s=duration_s)
        # with obstacles 99 % of all cells is out of reach: stop at 99 % of the coverable ones
        stop = 0.99 * _coverable_fraction(case) if obst else 0.99
        for seed in S:
            init = shared_starts(base.params, n, seed, obstacles)
            for safe in (False, True):
                spec = replace(case, params=replace(base.params, safe=safe), initial=init, stop_coverage=stop)
                group = f"{name}-{'safe' if safe else 'faithful'}"
                jobs += _jobs(group, spec, [seed], coverage_at=(320.0,))
                if safe and distributed:
                    jobs += _jobs(group, spec, [seed], engine="zenoh", coverage_at=(320.0,))
    radio_groups: list[tuple[str, str, float]] = []
    radio_base = replace(base, uavs=n_radio, params=replace(base.params, safe=True), duration_s=duration_s)
    for loss in losses:
        g = f"loss={loss:g}"
        radio_groups.append((g, "loss", loss))
        jobs += _jobs(g, replace(radio_base, radio=replace(base.radio, loss=loss)), S, coverage_at=(320.0,))
    for ms in latencies_ms:
        g = f"latency={ms:g}ms"
        radio_groups.append((g, "latency", ms))
        jobs += _jobs(g, replace(radio_base, radio=replace(base.radio, latency="constant", latency_ms=ms)), S,
                      coverage_at=(320.0,))
    rows = run_jobs(jobs, out, workers, label="safety", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    inproc = [r for r in rows if r["engine"] == "inproc"]
    zenoh = [r for r in rows if r["engine"] == "zenoh"]
    same = sum(1 for j in jobs if j.engine == "zenoh" and same_trajectory(out, j))

    def t99(g: str) -> list[float]:
        return _vals(inproc, g, "t99_free_s")

    def line(g: str, sel: list[dict[str, Any]], label: str = "", against: str = "") -> str:
        rs = [r for r in sel if r["group"] == g]
        seps = [r["min_separation_m"] for r in rs if r.get("min_separation_m") is not None]
        vs = (f"vs {against}: {compare(_vals(sel, g, 't99_free_s'), t99(against), 1, ' s')}" if against
              else "—")
        return (f"| {label or g} | {_count(sel, g, 't99_free_s')[0]}/{len(rs)} | "
                f"{_ci(sel, g, 't95_free_s')} | {_ci(sel, g, 't99_free_s')} | "
                f"{_ci(sel, g, 'ac_320s', 2, ' %', 100)} | "
                f"{sum(r['obstacle_intrusions'] for r in rs)} | {sum(r['out_of_area_s'] for r in rs):.1f} | "
                f"{_fmt(min(seps) if seps else None)} | {sum(r['separation_violations'] for r in rs)} | {vs} |")

    head = ["| runs | reach 99 % (n) | t95 (s) | t99 (s) | AC(320 s) | obstacle entries | "
            "out-of-area, all runs (s) | min separation (m) | separation violations | t99 compared |",
            "|---|---|---|---|---|---|---|---|---|---|"]

    def cost(name: str) -> str:
        sf, ff = mean_ci(t99(name + "-safe")), mean_ci(t99(name + "-faithful"))
        if not sf or not ff:
            return "—"
        return f"{100 * (sf[0] / ff[0] - 1):+.1f} % ({compare(t99(name + '-safe'), t99(name + '-faithful'), 1, ' s')})"

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    _safety_figures(figs, inproc, cases, radio_groups, lambda g: mean_ci(t99(g)), n_radio)
    ideal_safe = [r for r in rows if r["group"].endswith("-safe")]
    L = ["# Safety: what the safe policy guarantees and what it costs", "",
         f"`antiflock experiment safety` — {len(jobs)} runs ({len(zenoh)} of them on the distributed engine), "
         f"seeds 1…{seeds}, {(time.perf_counter() - t0) / 60:.1f} min (runs on disk are reused). Separation "
         "30 m, clearance 10 m. Faithful and safe runs of one seed start from the same poses. With the "
         f"obstacles, t95/t99 are taken over the coverable cells ({100 * (1 - _coverable_fraction()):.1f} % of "
         "the cells lie inside obstacles). "
         "See docs/safety.md for the guarantee, its assumptions and where it can be lost.", "",
         METHOD + " The guarantee's counts (entries, time out of the area, violations, the smallest distance) "
         "are totals and extremes over all runs, not means.", "",
         "## With the ideal radio: the guarantee", "",
         f"Over all {len(ideal_safe)} safe runs with the ideal radio ({len(ideal_safe) - len(zenoh)} single-process, "
         f"{len(zenoh)} distributed): obstacle entries **{sum(r['obstacle_intrusions'] for r in ideal_safe)}**, "
         f"time out of the area **{sum(r['out_of_area_s'] for r in ideal_safe):.1f} s**, separation violations "
         f"**{sum(r['separation_violations'] for r in ideal_safe)}**, smallest pair distance "
         f"**{min(r['min_separation_m'] for r in ideal_safe):.1f} m**. "
         + (f"The distributed runs (real agent processes over Zenoh) have the same trajectories as the "
            f"single-process ones in {same}/{len(zenoh)} runs." if zenoh else ""), "",
         "## Faithful against safe", "", *head]
    for name, _, _ in cases:
        L += [line(f"{name}-faithful", inproc), line(f"{name}-safe", inproc, against=f"{name}-faithful")]
        if zenoh:
            L.append(line(f"{name}-safe", zenoh, f"{name}-safe (distributed)"))
    L += ["", "Cost of safety in mean t99 (safe / faithful − 1, and Welch's test of the difference): "
          + ", ".join(f"{name}: {cost(name)}" for name, _, _ in cases)
          + " (goal: ≤ 10 % without obstacles, ≤ 25 % with them).", "",
          "![t99 faithful vs safe](figures/cost.png)", "",
          f"## The safe policy under a bad radio ({n_radio} UAVs)", "",
          "Loss is Bernoulli per delivery; latency is constant (in ticks of 0.2 s, rounded up). "
          "The guarantee assumes every pair in range hears each other within a few ticks; these rows "
          "show how it degrades when that fails. The last column compares each radio's t99 with loss=0's.",
          "", *head]
    L += [line(g, inproc, against="" if g == "loss=0" else "loss=0") for g, _, _ in radio_groups]
    L += ["", "![separation under loss and latency](figures/radio.png)", "",
          "![smallest pair distance per run](figures/min_separation.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report


def shared_starts(params: Params, n: int, seed: int,
                  obstacles: Sequence[Obstacle] = ()) -> tuple[tuple[float, float, float], ...]:
    """The starting poses a seed gives the faithful and the safe policy alike: drawn so that
    the safe policy's invariants hold (sim_world/initial.py)."""
    from sim_world.initial import initial_poses

    return tuple((float(r[0]), float(r[1]), float(r[2]))
                 for r in initial_poses(replace(params, safe=True), n, seed, obstacles))


def same_trajectory(out: Path, job: Job) -> bool:
    """A distributed run's trajectory equals, byte for byte, its single-process twin's."""
    a = out / "runs" / job.run_id / "trajectory.csv"
    b = out / "runs" / replace(job, engine="inproc").run_id / "trajectory.csv"
    try:
        return a.read_bytes() == b.read_bytes()
    except OSError:
        return False


def _safety_figures(figs: Path, rows: list[dict[str, Any]], cases: Sequence[tuple[str, int, bool]],
                    radio_groups: Sequence[tuple[str, str, float]],
                    ci_t99: Callable[[str], tuple[float, float] | None], n_radio: int) -> None:
    names = [c[0] for c in cases]
    x = np.arange(len(names))
    fig, ax = figure(figsize=(7, 4.2))
    for k, (pol, color) in enumerate((("faithful", "tab:gray"), ("safe", "tab:blue"))):
        cis = [ci_t99(f"{n}-{pol}") for n in names]
        ax.bar(x + (k - 0.5) * 0.38, [m[0] if m else 0.0 for m in cis], 0.38, yerr=[_half(m) for m in cis],
               capsize=3, color=color, label=pol)
        for i, n in enumerate(names):
            vals = [r["t99_free_s"] for r in rows if r["group"] == f"{n}-{pol}" and r.get("t99_free_s") is not None]
            ax.plot(np.full(len(vals), x[i] + (k - 0.5) * 0.38), vals, "k.", ms=3)
    ax.set_xticks(x, names)
    ax.set(ylabel="t99 (s; coverable cells)",
           title="Time to 99 % coverage: faithful vs safe (mean, 95 % CI; dots: seeds)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "cost.png", dpi=110)

    fig, axes = figure(1, 2, figsize=(9, 3.8), sharey=True)
    for ax, kind, unit in ((axes[0], "loss", "loss rate"), (axes[1], "latency", "latency (ms)")):
        groups = [(g, v) for g, k, v in radio_groups if k == kind]
        if kind == "latency":
            groups = [("loss=0", 200.0), *groups]
        xs = [v for _, v in groups]
        viol = [sum(r["separation_violations"] for r in rows if r["group"] == g) for g, _ in groups]
        mins = [min((r["min_separation_m"] for r in rows if r["group"] == g), default=np.nan) for g, _ in groups]
        ax.plot(xs, mins, "o-", label="smallest pair distance (m)")
        ax.bar(xs, viol, width=(xs[-1] - xs[0]) / 12 if len(xs) > 1 else 1, color="tab:red", alpha=0.6,
               label="separation violations (all seeds)")
        ax.axhline(30.0, color="k", ls=":", lw=1)
        ax.set(xlabel=unit + (" (one tick = 200 ms)" if kind == "latency" else ""))
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"safe policy, {n_radio} UAVs: Bernoulli loss")
    axes[1].set_title("constant latency")
    fig.tight_layout()
    fig.savefig(figs / "radio.png", dpi=110)

    fig, ax = figure(figsize=(7, 4.2))
    for i, n in enumerate(names):
        for k, (pol, color) in enumerate((("faithful", "tab:gray"), ("safe", "tab:blue"))):
            vals = [r["min_separation_m"] for r in rows if r["group"] == f"{n}-{pol}"]
            ax.plot(np.full(len(vals), i + (k - 0.5) * 0.3), vals, "o", color=color, ms=4,
                    label=pol if i == 0 else None)
    ax.axhline(30.0, color="k", ls=":", lw=1, label="separation (30 m)")
    ax.set_xticks(range(len(names)), names)
    ax.set(ylabel="smallest pair distance in the run (m)", title="Closest approach per run", ylim=(0, None))
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "min_separation.png", dpi=110)
