"""``antiflock experiment policies``: the built-in policies side by side — coverage time
against the physical lower bound, with 95 % confidence intervals, under the ideal radio and
a degraded one, and the new policy with safe flight on.

The lower bound of the time to cover the area is LB = L·W / (N · 2 Rs · v): every UAV
sweeping a strip as wide as its sensor, never over covered ground, from the first tick. The
report gives mean t99 / LB per policy and swarm size with a 95 % interval (Student's t over
the seeds that reached 99 %, and how many did), says which differences are beyond the noise
(Welch's t-test, deploy/stats.py), and repeats a few runs on the distributed engine to show
the same trajectories.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from antiflock_agents.mission import MissionSpec, RadioConfig
from antiflock_agents.params import Params

from .experiment import Job, raise_failures, run_jobs, write_rows
from .paper import same_trajectory
from .plots import figure
from .stats import METHOD, mean_ci, welch

__all__ = ["POLICIES", "lower_bound", "mean_ci", "policies_report"]

POLICIES = ("antiflock", "random", "sweep")
SIZES = (5, 10, 20)
DEGRADED = RadioConfig(latency="constant", latency_ms=1000.0, loss=0.3)

def lower_bound(p: Params, n: int) -> float:
    """LB = L·W / (N · 2 Rs · v), seconds."""
    return p.area_w * p.area_h / (n * 2.0 * p.Rs * p.v)


def _fmt(m: tuple[float, float] | None) -> str:
    if m is None:
        return "—"
    return f"{m[0]:.2f} ± {m[1]:.2f}" if math.isfinite(m[1]) else f"{m[0]:.2f}"


def policies_report(out: Path, *, seeds: int = 10, workers: int | None = 2, sizes: Sequence[int] = SIZES,
                    distributed: bool = True, duration_s: float = 1200.0, cluster: str | None = None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    S = list(range(1, seeds + 1))
    base = MissionSpec(duration_s=duration_s, name="policies")
    p = base.params
    jobs: list[Job] = []
    radios = (("ideal", RadioConfig()), ("degraded", DEGRADED))
    for radio_name, radio in radios:
        for policy in POLICIES:
            for n in sizes:
                spec = replace(base, uavs=n, policies=(policy,), radio=radio)
                jobs += [Job(f"{policy}-n{n}-{radio_name}", "", (), s, "inproc", spec) for s in S]
    for n in sizes:  # the new policy under safe flight
        spec = replace(base, uavs=n, policies=("sweep",), params=Params(safe=True))
        jobs += [Job(f"sweep-safe-n{n}-ideal", "", (), s, "inproc", spec) for s in S]
    twins = []
    if distributed:  # the same runs as real agent processes: byte-identical trajectories
        for n in sizes[:1]:
            spec = replace(base, uavs=n, policies=("sweep",))
            twins = [Job(f"sweep-n{n}-ideal", "", (), s, "zenoh", spec) for s in S[:2]]
    rows = run_jobs([*jobs, *twins], out, workers, label="policies", cluster=cluster)
    write_rows(rows, out / "results.csv")
    raise_failures(rows)
    inproc = [r for r in rows if r["engine"] == "inproc"]

    def ratios(group: str, n: int) -> tuple[list[float], int]:
        sel = [r for r in inproc if r["group"] == group]
        lb = lower_bound(p, n)
        return [r["t99_s"] / lb for r in sel if r.get("t99_s") is not None], len(sel)

    table: dict[tuple[str, int, str], tuple[tuple[float, float] | None, int, int]] = {}
    samples: dict[tuple[str, int, str], list[float]] = {}
    for radio_name, _ in radios:
        for policy in (*POLICIES, "sweep-safe"):
            if policy == "sweep-safe" and radio_name != "ideal":
                continue
            for n in sizes:
                vals, total = ratios(f"{policy}-n{n}-{radio_name}", n)
                table[(policy, n, radio_name)] = (mean_ci(vals), len(vals), total)
                samples[(policy, n, radio_name)] = vals

    def cell(policy: str, n: int, radio_name: str) -> str:
        m, reached, total = table[(policy, n, radio_name)]
        return f"{_fmt(m)} ({reached}/{total})"

    def beyond(a: tuple[str, int, str], b: tuple[str, int, str]) -> str:
        """Welch's test of mean t99 / LB of ``a`` against ``b``: lower / higher beyond the
        noise, or within it."""
        w = welch(samples[a], samples[b])
        if w is None:
            return "—"
        ma, mb = float(np.mean(samples[a])), float(np.mean(samples[b]))
        side = "lower" if w.diff < 0 else "higher"
        verdict = f"{side}, beyond the noise" if w.beyond else "within the noise"
        return f"{verdict} ({ma:.2f} vs {mb:.2f}, p = {w.p:.2g})"

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    fig, axes = figure(1, 2, figsize=(10, 4), sharey=True)
    for ax, (radio_name, _) in zip(axes, radios, strict=True):
        for policy, color in (("antiflock", "tab:gray"), ("random", "tab:orange"), ("sweep", "tab:blue"),
                              ("sweep-safe", "tab:cyan")):
            if (policy, sizes[0], radio_name) not in table:
                continue
            xs, ys, es = [], [], []
            for n in sizes:
                m = table[(policy, n, radio_name)][0]
                if m is not None:
                    xs.append(n)
                    ys.append(m[0])
                    es.append(m[1] if math.isfinite(m[1]) else 0.0)
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, color=color, label=policy)
        ax.axhline(1.8, color="k", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_title(f"{radio_name} radio" + (" (30 % loss, 1 s latency)" if radio_name == "degraded" else ""))
        ax.set_xlabel("UAVs N")
        ax.set_xticks(list(sizes))
    axes[0].set_ylabel("t99 / LB (mean, 95 % CI)")
    axes[0].legend()
    fig.savefig(figs / "t99_over_lb.png", dpi=110)

    same = sum(1 for j in twins if same_trajectory(out, j))
    L = ["# The policies side by side: coverage time against the lower bound", "",
         f"`antiflock experiment policies` — {len(jobs) + len(twins)} runs, seeds 1…{seeds}, the paper's area "
         f"({p.area_w:g} × {p.area_h:g} m, Rs = {p.Rs:g} m, v = {p.v:g} m/s, Rc = {p.Rc:g} m), missions of at "
         f"most {duration_s:g} s; the runs took {sum(r['wall_s'] or 0 for r in rows) / 60:.1f} min of wall time, "
         f"summed over runs ({workers} at a time; runs on disk are reused).", "",
         "LB = L·W / (N · 2 Rs · v) is the time the swarm needs if every UAV sweeps a strip as wide as its "
         "sensor over new ground from the first tick: " + ", ".join(f"N = {n}: {lower_bound(p, n):.1f} s"
                                                                   for n in sizes) + ". "
         "Each cell is the mean t99 / LB with its 95 % confidence interval (Student's t) over the seeds that "
         "reached 99 % within the mission, and how many did (n / runs); a policy that did not reach it in every "
         "run is better than its mean says only about the runs that did.", "", METHOD, "",
         "| policy | radio | " + " | ".join(f"N = {n}" for n in sizes) + " |",
         "|---|---|" + "---|" * len(sizes)]

    def rows_of(value: Callable[[str, int, str], str]) -> list[str]:
        """One table row per (radio, policy) studied: ``value(policy, n, radio)`` per swarm size."""
        return [f"| {'sweep, safe = true' if policy == 'sweep-safe' else policy} | {radio_name} | "
                + " | ".join(value(policy, n, radio_name) for n in sizes) + " |"
                for radio_name, _ in radios for policy in (*POLICIES, "sweep-safe")
                if (policy, sizes[0], radio_name) in table]

    def out_of_area(policy: str, n: int, radio_name: str) -> str:
        sel = [r["out_of_area_s"] for r in inproc if r["group"] == f"{policy}-n{n}-{radio_name}"]
        return f"{float(np.mean(sel)) if sel else math.nan:.1f}"

    L += rows_of(cell)
    L += ["", "Degraded: 30 % of deliveries lost (Bernoulli) and a constant 1 s latency (5 ticks).", "",
          "Time out of the area, mean over the runs (s; the paper's boundary processing keeps `antiflock` "
          "inside most of the time, safe flight keeps any policy inside):", "",
          "| policy | radio | " + " | ".join(f"N = {n}" for n in sizes) + " |",
          "|---|---|" + "---|" * len(sizes), *rows_of(out_of_area)]
    met = [n for n in sizes if (m := table[("sweep", n, "ideal")][0]) is not None and m[0] <= 1.8]
    L += ["", "## Comparisons", "",
          f"- The goal `sweep` was built for — mean t99 ≤ 1.8 × LB at every N — is met at "
          f"{', '.join(f'N = {n}' for n in met) if met else 'no N'} of {', '.join(str(n) for n in sizes)} "
          f"(ideal radio; the dashed line in the figure)."]
    for radio_name, _ in radios:
        for n in sizes:
            L.append(f"- {radio_name}, N = {n}: sweep against antiflock "
                     f"{beyond(('sweep', n, radio_name), ('antiflock', n, radio_name))}; against random "
                     f"{beyond(('sweep', n, radio_name), ('random', n, radio_name))}.")
    for n in sizes:
        a, b = table[("sweep", n, "ideal")][0], table[("sweep", n, "degraded")][0]
        if a is not None and b is not None:
            L.append(f"- sweep under the degraded radio, N = {n}: t99 / LB {b[0]:.2f} against {a[0]:.2f} "
                     f"({100 * (b[0] / a[0] - 1):+.0f} %; "
                     f"{beyond(('sweep', n, 'degraded'), ('sweep', n, 'ideal'))}).")
        s = table[("sweep-safe", n, "ideal")][0]
        if a is not None and s is not None:
            L.append(f"- sweep with safe = true, N = {n}: t99 / LB {s[0]:.2f} against {a[0]:.2f} "
                     f"({100 * (s[0] / a[0] - 1):+.0f} %; "
                     f"{beyond(('sweep-safe', n, 'ideal'), ('sweep', n, 'ideal'))}).")
    safe_rows = [r for r in inproc if r["group"].startswith("sweep-safe")]
    if safe_rows:
        L += ["", f"Safe flight, over all {len(safe_rows)} sweep runs with safe = true: separation violations "
                  f"**{sum(r['separation_violations'] for r in safe_rows)}**, time out of the area "
                  f"**{sum(r['out_of_area_s'] for r in safe_rows):.1f} s**, obstacle entries "
                  f"**{sum(r['obstacle_intrusions'] for r in safe_rows)}**."]
    if twins:
        L += ["", f"The distributed engine (one agent process per UAV over Zenoh, lockstep) flew {len(twins)} of "
                  f"the sweep runs again: the same trajectory, byte for byte, in {same}/{len(twins)}."]
    L += ["", "![t99 over LB](figures/t99_over_lb.png)", ""]
    report = out / "report.md"
    report.write_text("\n".join(L) + "\n")
    return report

