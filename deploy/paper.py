"""``antiflock experiment paper``, ``comms`` and ``safety``: the paper's experiments, the
communication study and the safety study, from the same machinery as any experiment.

Both write a Markdown report with PNG figures into ``--out`` (the runs themselves go to
``OUT/runs/``, resumable). The paper's published values are printed beside ours; where
the paper gives only a figure without numbers, its claim is stated in words.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.mission import PAPER_OBSTACLES, Event, MissionSpec
from antiflock_agents.params import Params

from .experiment import Job, mean_curves, raise_failures, run_jobs, write_rows
from .plots import _draw_obstacles, figure, plot_run

__all__ = ["comms_report", "paper_report", "safety_report", "same_trajectory"]

SIZES = (2, 3, 5, 8, 10, 15, 20)
BASE = MissionSpec(duration_s=2400.0, name="paper")


def _jobs(group: str, spec: MissionSpec, seeds: Sequence[int], engine: str = "inproc",
          coverage_at: tuple[float, ...] = ()) -> list[Job]:
    return [Job(group, "", (), s, engine, spec, coverage_at) for s in seeds]


def _mean(rows: list[dict[str, Any]], group: str, key: str) -> float | None:
    vals = [r[key] for r in rows if r["group"] == group and r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def _count(rows: list[dict[str, Any]], group: str, key: str) -> tuple[int, int]:
    sel = [r for r in rows if r["group"] == group]
    return sum(1 for r in sel if r.get(key) is not None), len(sel)


def _fmt(v: float | None, unit: str = "", nd: int = 1) -> str:
    return "—" if v is None else f"{v:.{nd}f}{unit}"


def paper_report(out: Path, *, seeds: int = 10, table1_runs: int = 50, workers: int | None = 2,
                 distributed: bool = True, cluster: str | None = None) -> Path:
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    jobs: list[Job] = []
    for n in SIZES:
        jobs += _jobs(f"antiflock-n{n}", replace(BASE, uavs=n), S)
    jobs += _jobs("random-n5", replace(BASE, policies=("random",)), S)
    jobs += _jobs("antiflock-n5", replace(BASE, uavs=5), range(seeds + 1, table1_runs + 1))  # Table 1, with
    jobs += _jobs("no-boundary-n5", replace(BASE, params=Params(boundary=False)), range(1, table1_runs + 1))
    jobs += _jobs("obstacles-n5", replace(BASE, obstacles=PAPER_OBSTACLES, duration_s=320.0, stop_coverage=None),
                  S, coverage_at=(320.0,))
    failures = replace(BASE, events=(Event(60.0, "kill", uav=0), Event(140.0, "kill", uav=2)))
    jobs += _jobs("failures-n5", failures, [1])
    if distributed:
        jobs += _jobs("antiflock-n5", replace(BASE, uavs=5), [1, 2, 3], engine="zenoh")
        jobs += _jobs("failures-n5", failures, [1], engine="zenoh")
    rows = run_jobs(jobs, out, workers, label="paper", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    inproc = [r for r in rows if r["engine"] == "inproc"]
    figs = out / "figures"
    figs.mkdir(exist_ok=True)

    # Fig. 2 and Fig. 5: mean AC(t)
    t, curves = mean_curves(out, [j for j in jobs if j.engine == "inproc"], 1200.0)
    fig, ax = figure(figsize=(7, 4.2))
    for n in SIZES:
        ax.plot(t, 100 * curves[f"antiflock-n{n}"], label=f"N = {n}")
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), xlim=(0, 1200),
           title=f"Fig. 2: mean cumulative coverage, {seeds} seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig2_coverage_vs_n.png", dpi=110)
    fig, ax = figure(figsize=(7, 4.2))
    ax.plot(t, 100 * curves["antiflock-n5"], label="anti-flocking")
    ax.plot(t, 100 * curves["random-n5"], label="random search")
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), xlim=(0, 1200),
           title="Fig. 5: anti-flocking vs random search, 5 UAVs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig5_antiflock_vs_random.png", dpi=110)

    # Fig. 3 and Fig. 4: instantaneous coverage and task time against N
    inst = [_mean([r for r in inproc if r["seed"] <= seeds], f"antiflock-n{n}", "instantaneous_mean") for n in SIZES]
    task = [_mean([r for r in inproc if r["seed"] <= seeds], f"antiflock-n{n}", "t99_s") for n in SIZES]
    slope, icept = np.polyfit(SIZES, [100 * (v or 0) for v in inst], 1)
    pred = slope * np.array(SIZES) + icept
    ss = np.sum((np.array([100 * (v or 0) for v in inst]) - pred) ** 2)
    r2 = 1 - ss / np.sum((np.array([100 * (v or 0) for v in inst]) - np.mean([100 * (v or 0) for v in inst])) ** 2)
    fig, ax = figure(figsize=(6, 4))
    ax.plot(SIZES, [100 * (v or 0) for v in inst], "o", label="ours (mean over the mission)")
    ax.plot(SIZES, pred, "-", label=f"fit {slope:.2f}·N + {icept:.2f} (R² = {r2:.3f})")
    ax.set(xlabel="N", ylabel="instantaneous coverage (%)", title="Fig. 3: instantaneous coverage against N")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figs / "fig3_instantaneous_vs_n.png", dpi=110)
    fig, ax = figure(figsize=(6, 4))
    ax.plot(SIZES, [v or np.nan for v in task], "o-")
    ax.set(xlabel="N", ylabel="mean time to 99 % (s)", title="Fig. 4: task time against N")
    fig.tight_layout()
    fig.savefig(figs / "fig4_task_time_vs_n.png", dpi=110)

    # §4.4: trajectories and per-UAV maps of the failure run (Figs. 8-9)
    fail_dir = out / "runs" / Job("failures-n5", "", (), 1, "inproc").run_id
    plot_run(fail_dir)
    _per_uav_maps(fail_dir, figs / "fig9_failure_maps.png")
    (figs / "fig8_failure_trajectories.png").write_bytes((fail_dir / "trajectories.png").read_bytes())

    # tables
    t1_with = _mean([r for r in inproc if r["group"] == "antiflock-n5"], "antiflock-n5", "out_of_area_s")
    t1_without = _mean(inproc, "no-boundary-n5", "out_of_area_s")
    n_with = sum(1 for r in inproc if r["group"] == "antiflock-n5")
    obst = [r for r in inproc if r["group"] == "obstacles-n5"]
    ac320 = float(np.mean([r["ac_320s"] for r in obst]))
    entries = [int(r["obstacle_intrusions"]) for r in obst]
    reached = {n: _count([r for r in inproc if r["seed"] <= seeds], f"antiflock-n{n}", "t99_s") for n in SIZES}
    fail = next(r for r in inproc if r["group"] == "failures-n5")
    fail_events = [json.loads(x) for x in (fail_dir / "events.jsonl").read_text().splitlines()]
    kills = [(e["uav"], e["tick"], e["t"]) for e in fail_events if e["event"] == "uav_failed"]
    dist_rows = [r for r in rows if r["engine"] == "zenoh"]
    wall = time.perf_counter() - t0

    L: list[str] = []
    L += ["# The paper, reproduced", "",
          f"`antiflock experiment paper` — {len(jobs)} runs ({len(dist_rows)} on the distributed engine); the runs "
          f"took {sum(r['wall_s'] or 0 for r in rows) / 60:.1f} min of wall time between them ({workers} in "
          f"parallel), this invocation {wall / 60:.1f} min (runs already on disk are reused). Engine: the "
          "single-process engine (`inproc`) unless stated; it runs the very agent code of the distributed "
          "engine, which gives identical trajectories in lockstep with the ideal radio (last section). Seeds "
          f"1…{seeds} unless stated; 2 km × 2 km, the paper's parameters (docs/algorithm.md).", ""]
    L += ["## Summary against the paper", "",
          "| experiment | paper | ours |", "|---|---|---|",
          "| Fig. 2: AC(t) reaches > 99 % for every swarm size | all sizes | "
          + ", ".join(f"N={n}: {a}/{b}" for n, (a, b) in reached.items()) + " runs reach 99 % within 2400 s |",
          f"| Fig. 3: instantaneous coverage grows linearly with N | linear | slope {slope:.2f} %/UAV, "
          f"R² = {r2:.3f} |",
          "| Fig. 4: task time falls with N and flattens | qualitative | "
          + ", ".join(f"{n}: {_fmt(v, ' s', 0)}" for n, v in zip(SIZES, task, strict=True)) + " |",
          "| Fig. 5: anti-flocking beats random search (5 UAVs) | qualitative | "
          f"t99 {_fmt(_mean(inproc, 'antiflock-n5', 't99_s'), ' s', 0)} "
          f"vs {_fmt(_mean(inproc, 'random-n5', 't99_s'), ' s', 0)} (random reaches 99 % in "
          f"{_count(inproc, 'random-n5', 't99_s')[0]}/{seeds} runs) |",
          f"| Table 1: out-of-area time without boundary processing | 77.55 s | {_fmt(t1_without, ' s', 2)} "
          f"({table1_runs} runs) |",
          f"| Table 1: with boundary processing | 12.16 s | {_fmt(t1_with, ' s', 2)} ({n_with} runs) |",
          f"| §4.3: AC at 320 s with three obstacles | 95.36 % | {100 * ac320:.2f} % ({len(obst)} runs) |",
          f"| §4.3: collisions with obstacles | none | **{sum(entries)} obstacle entries** in {len(obst)} runs "
          f"({', '.join(map(str, entries))}) |",
          f"| §4.4: mission completes with U1 failing at 60 s and U3 at 140 s | completes | "
          f"t99 = {_fmt(fail['t99_s'], ' s', 1)}; failures at " + ", ".join(f"UAV {u} tick {k} ({t:g} s)"
                                                                          for u, k, t in kills) + " |", ""]
    L += [f"Obstacle cells count in the area and can never be covered (max. reachable AC = "
          f"{100 * _coverable_fraction():.1f} %). The paper "
          "claims no collision; under its own rules targets inside or behind an obstacle pull UAVs in and the "
          "turn-rate limit keeps them from pulling out in time — we count every entry.", ""]
    L += ["## Figures", "",
          "![Fig. 2](figures/fig2_coverage_vs_n.png)", "", "![Fig. 3](figures/fig3_instantaneous_vs_n.png)", "",
          "![Fig. 4](figures/fig4_task_time_vs_n.png)", "", "![Fig. 5](figures/fig5_antiflock_vs_random.png)", "",
          "§4.4, Figs. 8–9: UAV 0 (the paper's U1) fails at 60 s, UAV 2 (U3) at 140 s:", "",
          "![Fig. 8](figures/fig8_failure_trajectories.png)", "", "![Fig. 9](figures/fig9_failure_maps.png)", ""]
    L += ["## Per swarm size", "", "| N | runs reaching 99 % | mean t90 (s) | mean t95 (s) | mean t99 (s) | "
          "mean instantaneous coverage | mean out-of-area (s) |", "|---|---|---|---|---|---|---|"]
    sub = [r for r in inproc if r["seed"] <= seeds]
    for n in SIZES:
        g = f"antiflock-n{n}"
        L.append(f"| {n} | {reached[n][0]}/{reached[n][1]} | {_fmt(_mean(sub, g, 't90_s'))} | "
                 f"{_fmt(_mean(sub, g, 't95_s'))} | {_fmt(_mean(sub, g, 't99_s'))} | "
                 f"{100 * (_mean(sub, g, 'instantaneous_mean') or 0):.2f} % | {_fmt(_mean(sub, g, 'out_of_area_s'))} |")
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


LOSSES = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)
LATENCIES_MS = (200.0, 500.0, 1000.0, 2000.0)


def comms_report(out: Path, *, seeds: int = 20, engine: str = "zenoh", workers: int | None = 1,
                 cluster: str | None = None) -> Path:
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    base = replace(BASE, duration_s=1800.0)
    jobs: list[Job] = []
    for loss in LOSSES:
        jobs += _jobs(f"loss={loss:g}", replace(base, radio=replace(base.radio, loss=loss)), S, engine)
    for ms in LATENCIES_MS[1:]:
        jobs += _jobs(f"latency={ms:g}ms", replace(base, radio=replace(base.radio, latency="constant",
                                                                         latency_ms=ms)), S, engine)
    rows = run_jobs(jobs, out, workers, label="comms", distributed_workers=workers or 1, cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    fig, (a1, a2) = figure(1, 2, figsize=(10, 4))
    for key, style in (("t95_s", "o-"), ("t99_s", "s--")):
        a1.plot([100 * x for x in LOSSES], [_mean(rows, f"loss={x:g}", key) or np.nan for x in LOSSES], style,
                label=key[:3])
        lat_groups = ["loss=0"] + [f"latency={ms:g}ms" for ms in LATENCIES_MS[1:]]
        a2.plot(LATENCIES_MS, [_mean(rows, g, key) or np.nan for g in lat_groups], style, label=key[:3])
    a1.set(xlabel="radio loss (%)", ylabel="mean time (s)", title="coverage time against loss")
    a2.set(xlabel="radio latency (ms)", ylabel="mean time (s)", title="coverage time against latency", xscale="log")
    a1.legend()
    a2.legend()
    fig.tight_layout()
    fig.savefig(figs / "comms.png", dpi=110)
    L = ["# How much communication does anti-flocking need?", "",
         f"5 UAVs, the paper's mission, {seeds} seeds per point, engine `{engine}` (lockstep: real agent processes "
         f"over Zenoh; the world's radio medium drops and delays beacons). {len(jobs)} runs, "
         f"{(time.perf_counter() - t0) / 60:.1f} min. Latency 200 ms is one tick.", "",
         "![comms](figures/comms.png)", "",
         "| radio | runs reaching 99 % | mean t95 (s) | mean t99 (s) | mean bytes/UAV/s | receptions lost |",
         "|---|---|---|---|---|---|"]
    groups = [f"loss={x:g}" for x in LOSSES] + [f"latency={ms:g}ms" for ms in LATENCIES_MS[1:]]
    for g in groups:
        sel = [r for r in rows if r["group"] == g]
        sent = sum(r["messages_delivered"] + r["messages_dropped"] for r in sel)
        lost = sum(r["messages_dropped"] for r in sel) / max(sent, 1)
        L.append(f"| {g} | {_count(rows, g, 't99_s')[0]}/{len(sel)} | {_fmt(_mean(rows, g, 't95_s'))} | "
                 f"{_fmt(_mean(rows, g, 't99_s'))} | {_fmt(_mean(rows, g, 'bytes_per_uav_s'), '', 0)} | "
                 f"{100 * lost:.0f} % |")
    L += ["", "Runs that do not reach 99 % within 1800 s count in the t99 mean only where they reached it "
          "(see the second column)."]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report


def _coverable_fraction(spec: MissionSpec | None = None) -> float:
    """The share of the grid's cells outside the obstacles (the most AC can reach); default:
    the paper's area with the three obstacles of §4.3."""
    from antiflock_agents.geometry import Grid
    from sim_world.metrics import GroundTruth

    spec = spec or MissionSpec(obstacles=PAPER_OBSTACLES)
    return float(GroundTruth(spec.params, Grid.from_params(spec.params), spec.obstacles, spec.uavs).max_coverage)


def safety_report(out: Path, *, seeds: int = 10, workers: int | None = 2, distributed: bool = True,
                  cluster: str | None = None) -> Path:
    """``antiflock experiment safety``: faithful against safe from the same starts (5 UAVs with
    the §4.3 obstacles, 5/10/20 without), the safe runs with the ideal radio repeated on the
    distributed engine, and the safe policy at 20 UAVs against radio loss and latency."""
    from sim_world.initial import initial_poses

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    cases = [("n5-obstacles", 5, True), ("n5", 5, False), ("n10", 10, False), ("n20", 20, False)]
    jobs: list[Job] = []
    for name, n, obst in cases:
        obstacles = PAPER_OBSTACLES if obst else ()
        base = replace(BASE, uavs=n, obstacles=obstacles, duration_s=2400.0)
        # with obstacles 99 % of all cells is out of reach: stop at 99 % of the coverable ones
        stop = 0.99 * _coverable_fraction(base) if obst else 0.99
        for seed in S:
            # the same starts for both policies: drawn so that the safe policy's invariants hold
            init = tuple((float(r[0]), float(r[1]), float(r[2]))
                         for r in initial_poses(Params(safe=True), n, seed, obstacles))
            for safe in (False, True):
                spec = replace(base, params=Params(safe=safe), initial=init, stop_coverage=stop)
                group = f"{name}-{'safe' if safe else 'faithful'}"
                jobs += _jobs(group, spec, [seed], coverage_at=(320.0,))
                if safe and distributed:
                    jobs += _jobs(group, spec, [seed], engine="zenoh", coverage_at=(320.0,))
    radio_groups: list[tuple[str, str, float]] = []
    n_radio = 20
    for loss in (0.0, 0.3, 0.5, 0.7):
        g = f"loss={loss:g}"
        radio_groups.append((g, "loss", loss))
        jobs += _jobs(g, replace(BASE, uavs=n_radio, params=Params(safe=True),
                                 radio=replace(BASE.radio, loss=loss)), S, coverage_at=(320.0,))
    for ms in (500.0, 1000.0, 2000.0):
        g = f"latency={ms:g}ms"
        radio_groups.append((g, "latency", ms))
        jobs += _jobs(g, replace(BASE, uavs=n_radio, params=Params(safe=True),
                                 radio=replace(BASE.radio, latency="constant", latency_ms=ms)), S,
                       coverage_at=(320.0,))
    rows = run_jobs(jobs, out, workers, label="safety", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    inproc = [r for r in rows if r["engine"] == "inproc"]
    zenoh = [r for r in rows if r["engine"] == "zenoh"]
    same = sum(1 for j in jobs if j.engine == "zenoh" and same_trajectory(out, j))

    def mean_t99(g: str) -> float | None:
        return _mean(inproc, g, "t99_free_s")

    def line(g: str, sel: list[dict[str, Any]], label: str = "") -> str:
        rs = [r for r in sel if r["group"] == g]
        ac = _mean(sel, g, "ac_320s")
        seps = [r["min_separation_m"] for r in rs if r.get("min_separation_m") is not None]
        return (f"| {label or g} | {_count(sel, g, 't99_free_s')[0]}/{len(rs)} | "
                f"{_fmt(_mean(sel, g, 't95_free_s'))} | {_fmt(_mean(sel, g, 't99_free_s'))} | "
                f"{_fmt(100 * ac if ac is not None else None, ' %', 2)} | "
                f"{sum(r['obstacle_intrusions'] for r in rs)} | {sum(r['out_of_area_s'] for r in rs):.1f} | "
                f"{_fmt(min(seps) if seps else None)} | {sum(r['separation_violations'] for r in rs)} |")

    head = ["| runs | reach 99 % | mean t95 (s) | mean t99 (s) | mean AC(320 s) | obstacle entries | "
            "out-of-area, all runs (s) | min separation (m) | separation violations |",
            "|---|---|---|---|---|---|---|---|---|"]

    def cost(name: str) -> str:
        sf, ff = mean_t99(name + "-safe"), mean_t99(name + "-faithful")
        return f"{100 * (sf / ff - 1):+.1f} %" if sf and ff else "—"

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    _safety_figures(figs, inproc, cases, radio_groups, mean_t99)
    ideal_safe = [r for r in rows if r["group"].endswith("-safe")]
    L = ["# Safety: what the safe policy guarantees and what it costs", "",
         f"`antiflock experiment safety` — {len(jobs)} runs ({len(zenoh)} of them on the distributed engine), "
         f"seeds 1…{seeds}, {(time.perf_counter() - t0) / 60:.1f} min (runs on disk are reused). Separation "
         "30 m, clearance 10 m. Faithful and safe runs of one seed start from the same poses. With the "
         f"obstacles, t95/t99 are taken over the coverable cells ({100 * (1 - _coverable_fraction()):.1f} % of "
         "the cells lie inside obstacles). "
         "See docs/safety.md for the guarantee, its assumptions and where it can be lost.", "",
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
        L += [line(f"{name}-faithful", inproc), line(f"{name}-safe", inproc)]
        if zenoh:
            L.append(line(f"{name}-safe", zenoh, f"{name}-safe (distributed)"))
    L += ["", "Cost of safety in mean t99 (safe / faithful − 1): "
          + ", ".join(f"{name}: {cost(name)}" for name, _, _ in cases)
          + " (goal: ≤ 10 % without obstacles, ≤ 25 % with them).", "",
          "![t99 faithful vs safe](figures/cost.png)", "",
          f"## The safe policy under a bad radio ({n_radio} UAVs)", "",
          "Loss is Bernoulli per delivery; latency is constant (in ticks of 0.2 s, rounded up). "
          "The guarantee assumes every pair in range hears each other within a few ticks; these rows "
          "show how it degrades when that fails.", "", *head]
    L += [line(g, inproc) for g, _, _ in radio_groups]
    L += ["", "![separation under loss and latency](figures/radio.png)", "",
          "![smallest pair distance per run](figures/min_separation.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report


def same_trajectory(out: Path, job: Job) -> bool:
    """A distributed run's trajectory equals, byte for byte, its single-process twin's."""
    a = out / "runs" / job.run_id / "trajectory.csv"
    b = out / "runs" / replace(job, engine="inproc").run_id / "trajectory.csv"
    try:
        return a.read_bytes() == b.read_bytes()
    except OSError:
        return False


def _safety_figures(figs: Path, rows: list[dict[str, Any]], cases: Sequence[tuple[str, int, bool]],
                    radio_groups: Sequence[tuple[str, str, float]], mean_t99: Any) -> None:
    names = [c[0] for c in cases]
    x = np.arange(len(names))
    fig, ax = figure(figsize=(7, 4.2))
    for k, (pol, color) in enumerate((("faithful", "tab:gray"), ("safe", "tab:blue"))):
        means = [mean_t99(f"{n}-{pol}") or 0.0 for n in names]
        ax.bar(x + (k - 0.5) * 0.38, means, 0.38, color=color, label=pol)
        for i, n in enumerate(names):
            vals = [r["t99_free_s"] for r in rows if r["group"] == f"{n}-{pol}" and r.get("t99_free_s") is not None]
            ax.plot(np.full(len(vals), x[i] + (k - 0.5) * 0.38), vals, "k.", ms=3)
    ax.set_xticks(x, names)
    ax.set(ylabel="t99 (s; coverable cells)", title="Time to 99 % coverage: faithful vs safe (dots: seeds)")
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
    axes[0].set_title("safe policy, 20 UAVs: Bernoulli loss")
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
