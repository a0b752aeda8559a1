"""Plots of a run directory: coverage curves and trajectories over the final map."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import Polygon as PolygonPatch
from matplotlib.patches import Rectangle

from sim_world.recording import read_csv

__all__ = ["figure", "plot_coverage_curves", "plot_run"]


def figure(*grid: int, figsize: tuple[float, float], **kw: Any) -> tuple[Figure, Any]:
    """A figure and its axes, without pyplot: no global backend or state is touched (the
    figure renders with Agg when saved), so importing antiflock never configures matplotlib."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **kw)


def _draw_obstacles(ax: Axes, obstacles: list[dict[str, Any]]) -> None:
    for ob in obstacles:
        style: dict[str, Any] = {"facecolor": "0.35", "edgecolor": "k", "alpha": 0.85, "zorder": 3}
        if ob["type"] == "circle":
            c = ob["center"]
            ax.add_patch(CirclePatch((c[0], c[1]), float(ob["radius"]), **style))
        elif ob["type"] == "rect":
            lo, hi = ob["min"], ob["max"]
            ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], **style))
        elif ob["type"] == "polygon":
            ax.add_patch(PolygonPatch(np.array(ob["vertices"]), closed=True, **style))


def plot_run(run_dir: Path) -> list[Path]:
    run_dir = Path(run_dir)
    scenario = json.loads((run_dir / "scenario.json").read_text())
    params = scenario["params"]
    m = read_csv(run_dir / "metrics.csv")
    out = []

    fig, ax = figure(figsize=(7, 4.2))
    ax.plot(m["t"], 100 * m["coverage"], label="cumulative AC(t)")
    ax.plot(m["t"], 100 * m["instantaneous"], label="instantaneous", alpha=0.7)
    for th in (90, 95, 99):
        ax.axhline(th, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("coverage (%)")
    ax.set_ylim(0, 101)
    ax.set_title(f"{scenario.get('name', '')}: {scenario['uavs']} UAVs, seed {scenario['seed']}")
    ax.legend(loc="lower right")
    fig.tight_layout()
    p = run_dir / "coverage.png"
    fig.savefig(p, dpi=110)
    out.append(p)

    tr = read_csv(run_dir / "trajectory.csv")
    fig, ax = figure(figsize=(6.4, 6.4))
    W, H = params["area_w"], params["area_h"]
    maps_path = run_dir / "maps.npz"
    if maps_path.exists():
        with np.load(maps_path) as z:
            uav_maps = [z[k] for k in z.files if k.startswith("uav")]
            if uav_maps:
                stamps = np.maximum.reduce(uav_maps).astype(float) * params["T"]
                stamps[stamps == 0] = np.nan
                im = ax.imshow(stamps, origin="lower", extent=(0, W, 0, H), cmap="viridis", alpha=0.55)
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="last visit (s)")
    ax.add_patch(Rectangle((0, 0), W, H, fill=False, edgecolor="k", lw=1.2))
    if params.get("boundary", True):
        L = params["layer"]
        ax.add_patch(Rectangle((L, L), W - 2 * L, H - 2 * L, fill=False, ls="--", edgecolor="0.3", lw=0.8))
    _draw_obstacles(ax, scenario.get("obstacles", []))
    if tr["uav"].size:
        for i in np.unique(tr["uav"]).astype(int):
            sel = tr["uav"] == i
            ax.plot(tr["x"][sel], tr["y"][sel], lw=0.8, label=f"UAV {i}")
            ax.plot(tr["x"][sel][-1], tr["y"][sel][-1], "o", ms=5, color=ax.lines[-1].get_color())
    pad = 0.05 * max(W, H)
    ax.set_xlim(-pad, W + pad)
    ax.set_ylim(-pad, H + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title("trajectories over the final coverage map")
    fig.tight_layout()
    p = run_dir / "trajectories.png"
    fig.savefig(p, dpi=110)
    out.append(p)
    return out


def plot_coverage_curves(path: Path, title: str, t: np.ndarray, curves: dict[str, np.ndarray]) -> Path:
    """Mean cumulative coverage against time, one line per group (an experiment's grid points)."""
    fig, ax = figure(figsize=(7, 4.2))
    for group, c in curves.items():
        ax.plot(t, 100 * c, label=group)
    ax.set(xlabel="t (s)", ylabel="mean AC(t) (%)", ylim=(0, 101), title=title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
