import math

import numpy as np

from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params
from antiflock_agents.targets import benefit, select_target

P = Params()
G = Grid.from_params(P)


def _fresh(tick=100):
    """All cells last seen at tick ``tick`` (stamp tick+1), so only the bracket differs."""
    return np.full(G.size, tick + 1, dtype=np.uint32)


def test_prefers_the_oldest_cell():
    stamps = _fresh()
    stamps[G.cell_of(1500, 1500)] = 1
    cell = select_target(P, G, stamps, 200, 1000.0, 1000.0, 0.0, (1000.0, 1000.0), [])
    assert cell == G.cell_of(1500, 1500)


def test_candidate_excludes_cells_under_the_sensor_and_nearer_a_neighbour():
    stamps = _fresh()
    stamps[G.cell_of(1012, 1012)] = 1  # under my own sensor: never a candidate
    stamps[G.cell_of(1700, 1000)] = 1  # nearer my neighbour at (1600, 1000)
    stamps[G.cell_of(400, 1000)] = 2
    cell = select_target(P, G, stamps, 200, 1000.0, 1000.0, 0.0, (1000.0, 1000.0), [(1600.0, 1000.0)])
    assert cell == G.cell_of(400, 1000)


def test_far_cells_tie_exactly_and_the_smallest_turn_wins():
    stamps = np.zeros(G.size, dtype=np.uint32)
    px, py = 1000.0, 1000.0
    near = G.disk_indices(px, py, 1300.0)
    stamps[near] = 50  # everything within 1.3 km recently seen
    lam, _ = benefit(P, G, stamps, 100, px, py, px, py)
    far = np.setdiff1d(np.arange(G.size), near)
    assert np.unique(lam[far]).size == 1  # exact ties: exp() below float resolution of ρ
    phi = math.radians(40.0)
    cell = select_target(P, G, stamps, 100, px, py, phi, (px, py), [])
    assert cell in far
    turn = np.abs(np.arctan2(G.cy[far] - py, G.cx[far] - px) - phi)
    assert abs(math.atan2(G.cy[cell] - py, G.cx[cell] - px) - phi) == turn.min()
    assert turn.min() < math.radians(3)  # nearly dead ahead, towards the corner


def test_tie_on_turn_prefers_the_right():
    # two unvisited cells symmetric about the heading; everything else fresh
    stamps = _fresh()
    a, b = G.cell_of(1512.5, 1212.5), G.cell_of(1512.5, 787.5)
    stamps[a] = stamps[b] = 1
    px, py = 1012.5, 1000.0
    cell = select_target(P, G, stamps, 200, px, py, 0.0, (px, py), [])
    assert cell == b  # clockwise: below the eastward heading


def test_falls_back_when_no_candidate():
    stamps = _fresh()
    nbrs = [(1000.0 + dx, 1000.0 + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
    cell = select_target(P, G, stamps, 200, 1000.0, 1000.0, 0.0, (1000.0, 1000.0), nbrs)
    assert math.hypot(G.cx[cell] - 1000, G.cy[cell] - 1000) > P.Rs


def test_the_candidate_set_is_the_cells_no_nearer_any_neighbour():
    """The neighbours are tested on the shrinking set of candidates: the same cells as
    testing every neighbour on the whole grid (eq. 13), whatever their number and order."""
    rng = np.random.default_rng(7)
    for _ in range(40):
        px, py = rng.uniform(0, 2000, 2)
        nbrs = [tuple(q) for q in rng.uniform(0, 2000, (int(rng.integers(1, 25)), 2))]
        stamps = rng.integers(0, 90, G.size).astype(np.uint32)
        d2 = (G.cx - px) ** 2 + (G.cy - py) ** 2
        cand = d2 > P.Rs**2
        for qx, qy in nbrs:
            cand &= (G.cx - qx) * (G.cx - qx) + (G.cy - qy) * (G.cy - qy) >= d2
        if not cand.any():
            continue
        lam, _ = benefit(P, G, stamps, 100, px, py, px, py)
        cell = select_target(P, G, stamps, 100, px, py, 0.5, (px, py), nbrs)
        assert cand[cell] and lam[cell] == lam[cand].max()


def _whole_grid_target(stamps, tick, px, py, phi, prev, nbrs, excluded=None):
    """Eqs. 12–14 the plain way: the benefit of every cell, the candidate mask of the whole
    grid, −∞ elsewhere, then the tie rule — what select_target must choose, bit for bit."""
    lam, d2 = benefit(P, G, stamps, tick, px, py, prev[0], prev[1])
    ok = np.ones(G.size, bool) if excluded is None else ~excluded
    cand = (d2 > P.Rs**2) & ok
    for qx, qy in nbrs:
        cand &= (G.cx - qx) * (G.cx - qx) + (G.cy - qy) * (G.cy - qy) >= d2
    if not cand.any():
        cand = (d2 > P.Rs**2) & ok
        if not cand.any():
            cand = ok if ok.any() else np.ones(G.size, bool)
    lam = np.where(cand, lam, -np.inf)
    ties = np.flatnonzero(lam == lam.max())
    c, s = math.cos(phi), math.sin(phi)
    tx, ty = G.cx[ties] - px, G.cy[ties] - py
    theta = np.arctan2(c * ty - s * tx, c * tx + s * ty)
    keep = np.abs(theta) == np.abs(theta).min()
    if keep.sum() > 1 and (theta[keep] < 0).any():
        keep &= theta < 0
    ties = ties[keep]
    return int(ties[np.argmin(d2[ties])])


def test_the_target_is_the_whole_grid_argmax_whatever_the_candidates():
    """The benefit is computed on the candidates alone (a few cells in a dense swarm, most
    of the grid when alone, the whole grid in the fallbacks): the chosen cell is the one the
    whole-grid computation chooses, ties included (old maps: far cells tie exactly)."""
    rng = np.random.default_rng(11)
    seen = {"few": 0, "many": 0, "fallback": 0}
    for case in range(300):
        px, py = rng.uniform(0, 2000, 2)
        k = int(rng.integers(0, 40))
        spread = rng.choice([60.0, 200.0, 2000.0])
        nbrs = [(float(qx), float(qy)) for qx, qy in np.clip(rng.normal((px, py), spread, (k, 2)), 0, 2000)]
        tick = int(rng.integers(1, 5000))
        stamps = rng.integers(0, tick + 2, G.size).astype(np.uint32) if case % 3 else _fresh(tick)
        excluded = (rng.random(G.size) < 0.3) if case % 5 == 0 else None
        if case % 17 == 0 and excluded is not None:
            excluded[:] = True  # nothing allowed: the last fallback
        prev = (float(rng.uniform(0, 2000)), float(rng.uniform(0, 2000)))
        phi = float(rng.uniform(-math.pi, math.pi))
        want = _whole_grid_target(stamps, tick, px, py, phi, prev, nbrs, excluded)
        got = select_target(P, G, stamps, tick, px, py, phi, prev, nbrs, excluded)
        assert got == want, case
        d2 = (G.cx - px) ** 2 + (G.cy - py) ** 2
        cand = d2 > P.Rs**2
        for qx, qy in nbrs:
            cand &= (G.cx - qx) ** 2 + (G.cy - qy) ** 2 >= d2
        n = int(cand.sum())
        seen["fallback" if n == 0 else "few" if 4 * n <= G.size else "many"] += 1
    assert min(seen.values()) >= 10, seen  # every path of select_target was taken
