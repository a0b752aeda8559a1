import csv
import json

import numpy as np
import pytest

from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from deploy.cli import main
from sim_world.engine import InprocEngine
from sim_world.initial import initial_poses

SHORT = dict(duration_s=40.0, stop_coverage=None)


def test_same_seed_same_trajectories():
    a = InprocEngine(MissionSpec(seed=7, **SHORT)).run()
    b = InprocEngine(MissionSpec(seed=7, **SHORT)).run()
    assert np.array_equal(a.trajectory, b.trajectory)
    assert np.array_equal(a.commands, b.commands)


def test_different_seeds_differ():
    a = InprocEngine(MissionSpec(seed=7, **SHORT)).run()
    b = InprocEngine(MissionSpec(seed=8, **SHORT)).run()
    assert not np.array_equal(a.trajectory, b.trajectory)


def test_random_policy_is_seeded_too():
    a = InprocEngine(MissionSpec(seed=3, policies=("random",), **SHORT)).run()
    b = InprocEngine(MissionSpec(seed=3, policies=("random",), **SHORT)).run()
    c = InprocEngine(MissionSpec(seed=4, policies=("random",), **SHORT)).run()
    assert np.array_equal(a.trajectory, b.trajectory)
    assert not np.array_equal(a.trajectory, c.trajectory)


def test_initial_poses_are_apart_and_inside():
    p = Params()
    poses = initial_poses(p, 20, 5)
    assert ((poses[:, :2] >= 0) & (poses[:, :2] <= 2000)).all()
    d = np.hypot(poses[:, None, 0] - poses[None, :, 0], poses[:, None, 1] - poses[None, :, 1])
    d[np.diag_indices(20)] = np.inf
    assert d.min() >= p.d_o


def test_turn_rate_never_exceeds_w_max():
    r = InprocEngine(MissionSpec(seed=2, **SHORT)).run()
    assert np.abs(r.commands).max() <= Params().w_max
    dphi = np.angle(np.exp(1j * np.diff(r.trajectory[:, :, 2], axis=0)))
    assert np.abs(dphi).max() <= Params().w_max * Params().T + 1e-12


def test_maps_agree_with_ground_truth():
    """Whatever the ground truth says is covered, the union of the agents' maps knows."""
    r = InprocEngine(MissionSpec(seed=2, **SHORT)).run()
    union = np.maximum.reduce([a.map.stamps for a in r.agents.values()]) > 0
    assert (union >= r.truth.covered).all()
    assert r.truth.covered.sum() > 0


def test_connected_agents_maps_converge():
    """With everyone in range of each other (small area), maps agree up to the last ticks."""
    p = Params(area_w=600, area_h=600, layer=100, Rc=2000)
    r = InprocEngine(MissionSpec(params=p, uavs=4, seed=1, duration_s=20, stop_coverage=None)).run()
    stamps = [a.map.stamps for a in r.agents.values()]
    last = r.summary["ticks"] - 1
    clip = last + 1 - 4  # documented bound: D + 3 ticks, D = 1 hop (everyone in range)
    older = np.maximum.reduce([np.where(s > clip, 0, s) for s in stamps])
    for s in stamps:
        assert (s >= older).all()


def test_obstacle_intrusions_are_counted_not_hidden():
    r = InprocEngine(MissionSpec(seed=0, obstacles=PAPER_OBSTACLES, duration_s=320, stop_coverage=None)).run()
    s = r.summary
    assert s["obstacle_intrusions"] == sum(s["obstacle_intrusions_per_uav"])
    assert s["coverage_final"] <= s["coverage_max_possible"] < 1.0


def test_cli_run_writes_the_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--engine", "inproc", "--seed", "1", "--duration", "30", "--out", str(out),
                 "--quiet", "--set", "k_s=0.6"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    for f in ("summary.json", "metrics.csv", "trajectory.csv", "events.jsonl", "scenario.json", "maps.npz",
              "coverage.png", "trajectories.png"):
        assert (out / f).stat().st_size > 0, f
    s = json.loads((out / "summary.json").read_text())
    for key in ("uavs", "seed", "engine", "ticks", "sim_time_s", "wall_s", "coverage_final", "t90_s", "t95_s",
                "t99_s", "out_of_area_s", "out_of_area_per_uav_s", "min_separation_m", "obstacle_intrusions"):
        assert key in s, key
    assert s["engine"] == "inproc" and s["uavs"] == 5 and s["t99_s"] is None and s["complete"] is True
    assert s["ticks"] == 151 and s["sim_time_s"] == pytest.approx(30.0)
    rows = list(csv.DictReader((out / "metrics.csv").read_text().splitlines()))
    assert len(rows) == s["ticks"] and {"t", "coverage", "instantaneous", "alive"} <= rows[0].keys()
    assert float(rows[-1]["coverage"]) == pytest.approx(s["coverage_final"])
    traj = list(csv.DictReader((out / "trajectory.csv").read_text().splitlines()))
    assert len(traj) == 5 * s["ticks"]
    assert json.loads((out / "scenario.json").read_text())["params"]["k_s"] == 0.6
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    from collections import Counter
    assert Counter(e["event"] for e in events) == s["event_counts"] | {"run_ended": 1}  # every event is counted
    assert events[0]["event"] == "run_started" and events[-1] == {
        "tick": 150, "t": 30.0, "event": "run_ended", "reason": "duration"}


def test_cli_rejects_bad_parameter(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path / "x"), "--set", "v=-3"]) == 2
    assert "v: must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.integration
def test_cli_default_out_dir(tmp_path):
    """`antiflock run` without --out writes runs/<timestamp>-…/ under the working directory
    (real processes: a CLI process of its own, so that nothing it sets stays in this one)."""
    import subprocess
    import sys

    from .zharness import leftovers

    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--duration", "2", "--quiet", "--no-plots"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    printed = proc.stdout.strip()
    assert printed.startswith("runs/") and (tmp_path / printed / "summary.json").exists()
    assert leftovers(str(tmp_path)) == []


def test_a_kept_back_tick_is_written_later_and_the_files_are_the_same(tmp_path, monkeypatch):
    """end_tick(write_later=True) — the distributed world's order, which writes tick k while
    the agents think about k + 1 — holds tick k's rows until write_tick, and the run
    directory ends up byte-identical to writing at once."""
    from sim_world.world import WorldSim

    spec = MissionSpec(seed=4, duration_s=60.0, stop_coverage=None)  # 301 ticks: summaries at 0, 50, …
    sim = WorldSim(spec, tmp_path / "direct", "inproc")
    sim.end_tick(0, {}, write_later=True)
    assert len((tmp_path / "direct" / "metrics.csv").read_text().splitlines()) <= 1  # no row yet
    sim.write_tick()
    assert (tmp_path / "direct" / "metrics.csv").read_text().splitlines()[1].startswith("0,")
    sim.finish("duration")

    InprocEngine(spec, out=tmp_path / "now").run()
    end_tick = WorldSim.end_tick
    monkeypatch.setattr(WorldSim, "end_tick", lambda self, k, answers: end_tick(self, k, answers, write_later=True))
    InprocEngine(spec, out=tmp_path / "later").run()
    for name in ("metrics.csv", "trajectory.csv", "events.jsonl"):
        assert (tmp_path / "now" / name).read_bytes() == (tmp_path / "later" / name).read_bytes(), name
    now, later = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("now", "later"))
    assert now.pop("wall_s") >= 0 and later.pop("wall_s") >= 0
    assert now == later
