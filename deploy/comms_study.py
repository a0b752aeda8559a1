"""``antiflock experiment comms``: what degraded communication changes in a swarm.

Five impairments of the radio, each a curve of points against the ideal radio (no loss, one
tick of latency, no bandwidth limit, no partition):

- **loss** — Bernoulli loss of each reception, 0 … 90 %;
- **latency** — a constant delay of 0.2 (one tick) … 5 s (the radio rounds a delay up to
  whole ticks: 0.5 s flies as 0.6 s, and the report says so);
- **bandwidth** — a limit per sender in bit/s, from above the ideal radio's offered load
  down to a tenth of it (beacons queue behind the sender's earlier ones, and one that would
  wait longer than ``radio.queue_s`` is dropped);
- **distance loss** — ``loss_edge``: the loss rate rises as (d/Rc)² towards the edge of the
  range, up to ``loss_edge`` there;
- **partition** — the swarm split in two halves by id (the lower ids and the upper ones,
  wherever they fly: harsher than a split by position) at ``partition_at`` seconds, healed
  after the given time.

Every point is flown by the faithful policy (the paper's anti-flocking) and the safe one
(the same with ``safe = true``: the escape-circle filter of docs/safety.md), from the same
starts (drawn so that the safe policy's invariants hold), with ≥ 20 seeds. What is measured
per run (docs/outputs.md): coverage time (t99), closest approach between two UAVs and
separation violations, the age of the neighbour poses a UAV acted on, the staleness of its
map against what the swarm has sensed, and duplicated coverage. Every mean has its 95 %
interval and every point is compared with the ideal radio of its policy by Welch's test,
Holm-corrected over the points of one impairment (deploy/stats.py); the report's
conclusions are generated from those numbers.

The runs use the single-process engine; a subset (seed 1 of the ideal radio and of each
impairment's middle point, both policies) is flown again as real agent processes over Zenoh
(lockstep), and the report says whether their trajectories are byte-identical to the
single-process ones and their measured values equal.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from antiflock_agents.mission import Event, MissionSpec

from .experiment import Job, raise_failures, run_jobs, run_result, write_rows
from .paper import BASE, same_trajectory, shared_starts
from .plots import figure
from .stats import ALPHA, METHOD, fmt_ci, holm, mean_ci, welch

__all__ = ["IDEAL", "METRICS", "POLICIES", "Impairment", "Point", "comms_report", "impairments"]

POLICIES = ("faithful", "safe")
IDEAL = "ideal"

LOSSES = (0.1, 0.3, 0.5, 0.7, 0.9)
LATENCIES_S = (0.5, 1.0, 2.0, 5.0)
BANDWIDTHS_BPS = (8000.0, 4000.0, 2000.0, 1000.0, 500.0)
EDGES = (0.25, 0.5, 0.75, 1.0)
PARTITIONS_S = (60.0, 120.0, 240.0)


@dataclass(frozen=True, slots=True)
class Point:
    """One point of an impairment's curve: its label (the run group's suffix), its position
    on the figure's axis, its tick label, and the mission it flies."""

    label: str
    x: float
    tick: str
    spec: MissionSpec


@dataclass(frozen=True, slots=True)
class Impairment:
    name: str
    xlabel: str
    ideal_x: float  # where the ideal radio sits on this axis
    ideal_tick: str
    points: tuple[Point, ...]
    xscale: str = "linear"


@dataclass(frozen=True, slots=True)
class Metric:
    key: str  # the results row's column
    name: str  # in tables and figures
    unit: str
    scale: float = 1.0  # row value × scale is shown
    nd: int = 1


METRICS = (
    Metric("t99_s", "t99", " s"),
    Metric("min_separation_m", "closest approach", " m"),
    Metric("neighbour_age_s_mean", "neighbour-pose age, mean", " s", nd=2),
    Metric("neighbour_age_s_p99", "neighbour-pose age, p99", " s", nd=2),
    Metric("neighbours_per_decision", "neighbours held per decision", "", nd=2),
    Metric("map_staleness_mean", "map staleness", " %", 100.0),
    Metric("duplicated_coverage", "duplicated coverage", " %", 100.0),
)
FIGURE_METRICS = ("t99_s", "min_separation_m", "neighbour_age_s_mean", "neighbours_per_decision", "map_staleness_mean",
                  "duplicated_coverage")


def _flown_latency(s: float, T: float) -> float:
    """The latency a constant ``s`` seconds flies: the radio rounds it up to whole ticks."""
    return round(max(1, math.ceil(s / T - 1e-9)) * T, 9)


def _radio(spec: MissionSpec, **kw: Any) -> MissionSpec:
    return replace(spec, radio=replace(spec.radio, **kw))


def impairments(base: MissionSpec, *, losses: Sequence[float] = LOSSES, latencies_s: Sequence[float] = LATENCIES_S,
                bandwidths_bps: Sequence[float] = BANDWIDTHS_BPS, edges: Sequence[float] = EDGES,
                partitions_s: Sequence[float] = PARTITIONS_S, partition_at: float = 30.0) -> list[Impairment]:
    """The study's impairments of ``base`` (which must fly the ideal radio); an empty
    sequence leaves that impairment out."""
    if not base.radio.ideal:
        raise ValueError("the base mission must fly the ideal radio: every point is compared with it")
    T = base.params.T
    if any(s <= T for s in latencies_s):
        raise ValueError(f"latencies must be longer than one tick ({T:g} s), the ideal radio's")
    if partitions_s and base.uavs < 2:
        raise ValueError("a partition needs at least two UAVs")
    half = base.uavs // 2
    groups = (tuple(range(half)), tuple(range(half, base.uavs)))
    out = [
        Impairment("loss", "reception loss (%)", 0.0, "0", tuple(
            Point(f"loss={x:g}", 100 * x, f"{100 * x:g}", _radio(base, loss=x)) for x in losses)),
        Impairment("latency", "latency (s; rounded up to whole ticks)", T, f"{T:g}", tuple(
            Point(f"latency={s:g}s", _flown_latency(s, T), f"{_flown_latency(s, T):g}",
                  _radio(base, latency="constant", latency_ms=1000 * s)) for s in latencies_s), xscale="log"),
        Impairment("bandwidth", "bandwidth per sender (bit/s; ideal: none)", 0.0, "none", tuple(
            Point(f"bandwidth={b:g}", float(i + 1), f"{b:g}", _radio(base, bandwidth_bps=b))
            for i, b in enumerate(bandwidths_bps))),
        Impairment("distance loss", "loss at the edge of the range (%; (d/Rc)² inside)", 0.0, "0", tuple(
            Point(f"edge={e:g}", 100 * e, f"{100 * e:g}", _radio(base, loss_edge=e)) for e in edges)),
        Impairment("partition", f"partition from {partition_at:g} s, healed after (s)", 0.0, "none", tuple(
            Point(f"partition={d:g}s", d, f"{d:g}", replace(base, events=(
                *base.events, Event(partition_at, "partition", groups=groups),
                Event(partition_at + d, "heal")))) for d in partitions_s)),
    ]
    return [imp for imp in out if imp.points]


def _group(policy: str, label: str) -> str:
    return f"{policy}/{label}"


def comms_report(out: Path, *, seeds: int = 20, workers: int | None = 2, distributed: bool = True,
                 cluster: str | None = None, duration_s: float = 1800.0, base: MissionSpec = BASE,
                 partition_at: float = 30.0, **points: Any) -> Path:
    """The communication study (module docstring). ``points``: the impairments' values
    (:func:`impairments`' keywords; the study's by default). ``base``: the mission (the
    paper's, 5 UAVs; a smaller one makes a quick check of the report)."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    base = replace(base, duration_s=duration_s)
    imps = impairments(base, partition_at=partition_at, **points)
    S = list(range(1, seeds + 1))
    starts = {s: shared_starts(base.params, base.uavs, s, base.obstacles) for s in S}

    def flown(spec: MissionSpec, policy: str, seed: int) -> MissionSpec:
        return replace(spec, params=replace(spec.params, safe=policy == "safe"), initial=starts[seed])

    def jobs_of(label: str, spec: MissionSpec, seeds_: Sequence[int], engine: str = "inproc") -> list[Job]:
        return [Job(_group(pol, label), "", (), s, engine, flown(spec, pol, s)) for pol in POLICIES for s in seeds_]

    jobs = jobs_of(IDEAL, base, S)
    for imp in imps:
        for pt in imp.points:
            jobs += jobs_of(pt.label, pt.spec, S)
    twins: list[Job] = []
    if distributed:
        twins = jobs_of(IDEAL, base, S[:1], engine="zenoh")
        for imp in imps:
            pt = imp.points[(len(imp.points) - 1) // 2]
            twins += jobs_of(pt.label, pt.spec, S[:1], engine="zenoh")
    rows = run_jobs([*jobs, *twins], out, workers, label="comms", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        r["neighbours_per_decision"] = _per_decision(r)
        if r["engine"] == "inproc":
            groups.setdefault(r["group"], []).append(r)

    def runs(group: str) -> list[dict[str, Any]]:
        return groups.get(group, [])

    def vals(group: str, key: str, scale: float = 1.0) -> list[float]:
        return [scale * float(r[key]) for r in runs(group) if r.get(key) is not None]

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    _figure(figs / "comms.png", imps, vals)

    p = base.params
    ideal_bps = [8 * x for x in vals(_group("faithful", IDEAL), "bytes_per_uav_s")]
    L = ["# What degraded communication changes in an anti-flocking swarm", "",
         f"`antiflock experiment comms` — {base.uavs} UAVs, "
         + ("the paper's mission" if (p.area_w, p.area_h) == (2000, 2000)
            else f"a {p.area_w:g} m × {p.area_h:g} m area")
         + f" (Rs = {p.Rs:g} m, Rc = {p.Rc:g} m, v = {p.v:g} m/s, T = {p.T:g} s), missions of at most "
         f"{duration_s:g} s that stop at 99 % coverage, {seeds} seeds per point, the faithful policy (the paper's "
         "anti-flocking) and the safe one (`safe = true`) from the same starts. "
         f"{len(jobs)} single-process runs and {len(twins)} on real agent processes; "
         f"{sum(r['wall_s'] or 0 for r in rows) / 60:.1f} min of run time summed over runs, "
         f"{(time.perf_counter() - t0) / 60:.1f} min for this report (runs on disk are reused).", "",
         "The ideal radio: no loss, one tick of latency, no bandwidth limit, no partition; every point is "
         "compared with it, for the same policy. " + METHOD + " Within one impairment, one policy and one "
         "measure, the points are one family of tests, Holm-corrected (the family-wise error stays below "
         f"{ALPHA:g}); the tables give each test's own p.", "",
         "What is measured (docs/outputs.md):", "",
         "- **t99**, the time to 99 % coverage, over the runs that reached it (k/n beside it: a point where "
         "fewer runs reached 99 % is worse than its mean says);",
         "- **closest approach**, the smallest distance between two UAVs in a run, and **violations**, the times "
         f"a pair came closer than the separation of {p.separation:g} m (each entry once), per run;",
         "- **neighbour-pose age**, how old the neighbour poses a UAV acted on were (mean over every decision and "
         f"neighbour, and p99). Only neighbours still held count — heard within the last {p.neighbour_hold:g} s — "
         "so under heavy loss the age is capped near that hold plus the latency, and the loss shows instead in "
         "**neighbours held per decision** (pose samples ÷ (agents × ticks));",
         "- **map staleness**, the cells the swarm has sensed that a UAV's map does not know, mean per UAV-tick "
         "in % of the grid;",
         f"- **duplicated coverage**, the share of the cells entering a sensor that some UAV had sensed within "
         f"the last {p.duplicate_window:g} s.", "",
         "Runs stop at 99 % coverage, so every measure but t99 is taken over a run whose length the impairment "
         "itself changes: a longer run has more chances of a close approach, and spends more of its time in the "
         "late phase where most cells entering a sensor were seen before. Read a change of those measures "
         "together with the change of t99.", "",
         "![comms](figures/comms.png)", ""]
    L += _conclusions(imps, vals, runs)
    for imp in imps:
        L += ["", f"## {imp.name[0].upper()}{imp.name[1:]}", ""]
        if imp.name == "bandwidth" and ideal_bps:
            L += [f"The ideal radio's offered load is {fmt_ci(ideal_bps, 0)} bit/s per UAV (faithful); the limits "
                  "run from above it to below a tenth of it. `offered B/UAV/s` counts every beacon a UAV sends, "
                  "queued, delivered or dropped.", ""]
        if imp.name == "latency":
            L += ["A constant latency is rounded up to whole ticks: the points are the latencies flown "
                  "(asked: " + ", ".join(f"{pt.label.split('=')[1]}" for pt in imp.points) + ").", ""]
        if imp.name == "partition":
            L += [f"The swarm is split by id (UAVs 0…{base.uavs // 2 - 1} | {base.uavs // 2}…{base.uavs - 1}) "
                  f"at {partition_at:g} s, wherever they fly, and healed after the time given; the receptions "
                  "the partition cuts are not counted as lost.", ""]
        L += ["| point | policy | reached 99 % | t99 (s) | closest approach (m) | violations per run | "
              "neighbour age mean / p99 (s) | neighbours held | map staleness (%) | duplicated (%) | "
              "offered B/UAV/s | receptions lost | t99 against the ideal |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for label, _, tick in _labels(imp):
            for pol in POLICIES:
                g = _group(pol, label)
                sel = runs(g)
                sent = sum(r["messages_delivered"] + r["messages_dropped"] for r in sel)
                lost = sum(r["messages_dropped"] for r in sel) / max(sent, 1)
                w = welch(vals(g, "t99_s"), vals(_group(pol, IDEAL), "t99_s"))
                vs = "(the reference)" if label == IDEAL else ("—" if w is None else w.says(1, " s"))
                L.append(f"| {'ideal' if label == IDEAL else tick} | {pol} | {len(vals(g, 't99_s'))}/{len(sel)} | "
                         f"{fmt_ci(vals(g, 't99_s'))} | {fmt_ci(vals(g, 'min_separation_m'))} | "
                         f"{fmt_ci(vals(g, 'separation_violations'), 2)} | "
                         f"{fmt_ci(vals(g, 'neighbour_age_s_mean'), 2)} / {fmt_ci(vals(g, 'neighbour_age_s_p99'), 2)}"
                         f" | {fmt_ci(vals(g, 'neighbours_per_decision'), 2)} | "
                         f"{fmt_ci(vals(g, 'map_staleness_mean', 100.0))} | "
                         f"{fmt_ci(vals(g, 'duplicated_coverage', 100.0))} | {fmt_ci(vals(g, 'bytes_per_uav_s'), 0)} | "
                         f"{100 * lost:.0f} % | {vs} |")
        if imp.name == "partition":
            L += ["", "After the heal (`rejoin_convergence_ticks`: until a UAV and its neighbours know as many cells "
                      "within one sensor disk):", "",
                  "| healed after | policy | runs still flying at the heal | UAVs reconverged | reconvergence, "
                  "mean per run (s) |", "|---|---|---|---|---|"]
            for pt in imp.points:
                heal = partition_at + pt.x
                for pol in POLICIES:
                    sel = runs(_group(pol, pt.label))
                    flying = [r for r in sel if (r["sim_time_s"] or 0) >= heal]
                    rec = [(_summary(out, r["run"]) or {}).get("rejoin_convergence_ticks") or [] for r in flying]
                    per_run = [p.T * float(np.mean(x)) for x in rec if x]
                    L.append(f"| {pt.tick} s | {pol} | {len(flying)}/{len(sel)} | {sum(len(x) for x in rec)} | "
                             f"{fmt_ci(per_run)} (n = {len(per_run)}) |")
    if twins:
        same = [j for j in twins if same_trajectory(out, j)]
        equal = [j for j in twins if _same_measures(out, j)]
        L += ["", "## The same runs on real processes", "",
              f"{len(twins)} runs (seed 1 of the ideal radio and of each impairment's middle point, both policies) "
              "flown again by one agent process per UAV over Zenoh, lockstep, the world's radio medium dropping, "
              "delaying and queueing the beacons, against the single-process engine: the same trajectory, byte for "
              f"byte, in **{len(same)}/{len(twins)}**; the same values of every measure above in "
              f"**{len(equal)}/{len(twins)}**"
              + ("." if len(same) == len(equal) == len(twins) else
                 f" (differing: {', '.join(j.run_id for j in twins if j not in same or j not in equal)}).")]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report


def _per_decision(row: dict[str, Any]) -> float | None:
    """Neighbour poses acted on per agent decision: samples ÷ (agents counted × ticks)."""
    n, uavs, ticks = row.get("neighbour_age_samples"), row.get("neighbour_age_uavs"), row.get("ticks")
    if n is None or not uavs or not ticks:
        return None
    return float(n) / (float(uavs) * float(ticks))


def _summary(out: Path, run_id: str) -> dict[str, Any] | None:
    """A complete run's summary, read back through the experiments' checked reader, or None."""
    result = run_result(out / "runs" / run_id)
    return None if isinstance(result, str) else result[0]


MEASURED = ("t99_s", "min_separation_m", "separation_violations", "neighbour_age_s_mean", "neighbour_age_s_p99",
            "neighbour_age_samples", "map_staleness_mean", "duplicated_coverage", "bytes_per_uav_s",
            "messages_delivered", "messages_dropped")


def _same_measures(out: Path, job: Job) -> bool:
    """A distributed run measured the same values as its single-process twin."""
    a, b = _summary(out, job.run_id), _summary(out, replace(job, engine="inproc").run_id)
    return a is not None and b is not None and all(a.get(k) == b.get(k) for k in MEASURED)


Values = Callable[..., list[float]]


def _labels(imp: Impairment) -> list[tuple[str, float, str]]:
    return [(IDEAL, imp.ideal_x, imp.ideal_tick), *((pt.label, pt.x, pt.tick) for pt in imp.points)]


def _figure(path: Path, imps: Sequence[Impairment], vals: Values) -> None:
    by_key = {m.key: m for m in METRICS}
    rows = [by_key[k] for k in FIGURE_METRICS]
    fig, axes = figure(len(rows), len(imps), figsize=(3.3 * len(imps), 2.4 * len(rows)), sharey="row",
                       squeeze=False)
    for j, imp in enumerate(imps):
        pts = _labels(imp)
        xs0 = [x for _, x, _ in pts]
        for i, m in enumerate(rows):
            ax = axes[i][j]
            for k, (pol, color) in enumerate((("faithful", "tab:gray"), ("safe", "tab:blue"))):
                cis = [mean_ci(vals(_group(pol, label), m.key, m.scale)) for label, _, _ in pts]
                shift = (k - 0.5) * 0.015
                # side by side, not on top of each other
                xs = ([x * (1 + 4 * shift) for x in xs0] if imp.xscale == "log"
                      else [x + shift * (max(xs0) - min(xs0)) for x in xs0])
                ys = [c[0] if c else math.nan for c in cis]
                err = [c[1] if c and math.isfinite(c[1]) else math.nan for c in cis]  # one run: no bar
                ax.errorbar(xs, ys, yerr=err, marker="o", ms=3, capsize=2, color=color, label=pol)
            ax.set_xscale(imp.xscale)
            ax.set_xticks(xs0, [t for _, _, t in pts], fontsize=7)
            ax.minorticks_off()
            if j == 0:
                ax.set_ylabel(f"{m.name}\n({m.unit.strip() or 'count'}; mean, 95 % CI)", fontsize=8)
            if i == 0:
                ax.set_title(imp.name)
            if i == len(rows) - 1:
                ax.set_xlabel(imp.xlabel, fontsize=7)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def _conclusions(imps: Sequence[Impairment], vals: Values, runs: Callable[[str], list[dict[str, Any]]]) -> list[str]:
    """The findings, generated from the numbers: per impairment and policy, each measure at
    the ideal radio and at the impairment's last (strongest) point with their intervals, the
    change and its p, and the points whose difference to the ideal radio is beyond the noise
    after Holm's correction over the impairment's points; then separation under every
    impairment."""
    L = ["## Conclusions", "",
         "Each cell: the mean with its 95 % interval at the ideal radio → at the impairment's strongest point "
         "(n runs each), the change and its p (Welch); then the points at which the difference to the ideal "
         "radio is beyond the noise after Holm's correction over the impairment's points, or *within the noise* "
         "at every point. *No test*: a point with fewer than two values (t99: fewer than two runs reached 99 %).",
         "", "| impairment | policy | " + " | ".join(m.name for m in METRICS) + " |",
         "|---|---|" + "---|" * len(METRICS)]
    moved: dict[tuple[str, str], list[str]] = {}
    tests = 0
    for imp in imps:
        last = imp.points[-1]
        for pol in POLICIES:
            cells = []
            for m in METRICS:
                ref = vals(_group(pol, IDEAL), m.key, m.scale)
                ws = [welch(vals(_group(pol, pt.label), m.key, m.scale), ref) for pt in imp.points]
                tests += sum(w is not None for w in ws)
                keep = holm([None if w is None else w.p for w in ws])
                end = vals(_group(pol, last.label), m.key, m.scale)
                at = [pt.tick for pt, k in zip(imp.points, keep, strict=True) if k]
                untested = [pt.tick for pt, w in zip(imp.points, ws, strict=True) if w is None]
                cell = (f"{fmt_ci(ref, m.nd)} (n = {len(ref)}) → {fmt_ci(end, m.nd)} (n = {len(end)})")
                a, b = (float(np.mean(ref)) if ref else None), (float(np.mean(end)) if end else None)
                if a and b is not None:
                    cell += f", {100 * (b / a - 1):+.0f} %".replace("-", "−")
                if ws[-1] is not None:
                    cell += f", p = {ws[-1].p:.2g}"
                if len(untested) < len(ws):
                    cell += "; " + (f"beyond the noise at {', '.join(at)}" if at else "within the noise")
                if untested:
                    cell += f"; no test at {', '.join(untested)}"
                cells.append(cell)
                if at:
                    moved.setdefault((imp.name, pol), []).append(f"{m.name} (at {', '.join(at)})")
            span = last.tick if len(imp.points) == 1 else f"{imp.points[0].tick} … {last.tick}"
            L.append(f"| {imp.name} ({span}) | {pol} | " + " | ".join(cells) + " |")
    L += ["", f"{tests} tests in all; at p < {ALPHA:g} each, about {ALPHA * tests:.0f} of them would come out "
              "beyond the noise by chance without the correction.", ""]
    for imp in imps:
        for pol in POLICIES:
            got = moved.get((imp.name, pol), [])
            L.append(f"- **{imp.name}, {pol}**: " + ("; ".join(got) + " beyond the noise"
                                                      if got else "no measure moved beyond the noise") + ".")
    points = [(IDEAL, "ideal radio"), *((pt.label, f"{imp.name} {pt.tick}") for imp in imps for pt in imp.points)]
    for pol in POLICIES:
        counts = [(name, [int(r["separation_violations"] or 0) for r in runs(_group(pol, label))])
                  for label, name in points]
        worst = [f"{name}: {sum(v)} in {sum(1 for x in v if x)} of {len(v)} runs" for name, v in counts if sum(v)]
        closest = min((x for label, _ in points for x in vals(_group(pol, label), "min_separation_m")),
                      default=math.nan)
        L.append(f"- **Separation, {pol}**: {sum(sum(v) for _, v in counts)} violations over every point of every "
                 "impairment" + (f" ({'; '.join(worst)})" if worst else "")
                 + f"; the closest approach of any run was {closest:.1f} m.")
    return L
