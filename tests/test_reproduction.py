"""Checks against the paper's published figures (§4). Each runs the single-process
engine with the paper's parameters; about a minute in all on 2 cores."""

import numpy as np
import pytest

from antiflock_agents.mission import PAPER_OBSTACLES, MissionSpec
from antiflock_agents.params import Params
from sim_world.engine import InprocEngine

pytestmark = [pytest.mark.reproduction, pytest.mark.long]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_five_uavs_reach_99_percent_within_900_s(seed):
    s = InprocEngine(MissionSpec(seed=seed, duration_s=900)).run().summary
    assert s["t99_s"] is not None and s["t99_s"] <= 900
    assert s["coverage_final"] >= 0.99


def test_obstacle_scenario_coverage_at_320_s():
    """§4.3: 95.36% at 320 s. Cells inside obstacles count and can never be covered.
    The paper claims no collision; under these rules UAVs do enter obstacles —
    the entries are counted here and reported, never hidden."""
    cov, entries = [], []
    for seed in range(10):
        s = InprocEngine(MissionSpec(seed=seed, obstacles=PAPER_OBSTACLES, duration_s=320,
                                     stop_coverage=None)).run().summary
        cov.append(s["coverage_final"])
        entries.append(s["obstacle_intrusions"])
    print(f"\n§4.3 mean AC(320 s) = {100 * np.mean(cov):.2f}% (paper 95.36%); obstacle entries per run: {entries}")
    assert np.mean(cov) >= 0.93


def test_boundary_processing_cuts_out_of_area_time_threefold():
    """Table 1: 77.55 s without vs 12.16 s with, summed over 5 UAVs per mission."""
    with_b, without_b = [], []
    for seed in range(10):
        with_b.append(InprocEngine(MissionSpec(seed=seed)).run().summary["out_of_area_s"])
        without_b.append(InprocEngine(MissionSpec(seed=seed, params=Params(boundary=False))).run()
                         .summary["out_of_area_s"])
    print(f"\nTable 1: without {np.mean(without_b):.2f} s (paper 77.55), with {np.mean(with_b):.2f} s (paper 12.16)")
    assert np.mean(without_b) >= 3 * np.mean(with_b)
