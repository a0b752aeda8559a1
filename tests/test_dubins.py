"""bench/dubins.py: the shortest paths of bounded turning radius behind bench/central_plan.py."""

from __future__ import annotations

import math

import numpy as np

from bench import dubins

R = 90.0


def _fly(x: float, y: float, h: float, word: tuple[int, int, int], parts: np.ndarray) -> tuple[float, float, float]:
    """Follow a word's parts exactly (arcs about their centres, the straight along h)."""
    for turn, v in zip(word, parts, strict=True):
        if turn == 0:
            x, y = x + v * R * math.cos(h), y + v * R * math.sin(h)
        else:
            ox, oy = x - turn * R * math.sin(h), y + turn * R * math.cos(h)
            h += turn * v
            x, y = ox + turn * R * math.sin(h), oy - turn * R * math.cos(h)
    return x, y, h


def test_every_word_that_exists_ends_at_the_goal_pose():
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(400):
        x0, y0, x1, y1 = rng.uniform(-500, 500, 4)
        h0, h1 = rng.uniform(-math.pi, math.pi, 2)
        w = dubins.paths(x0, y0, h0, x1, y1, h1, R)
        for k, word in enumerate(dubins.WORDS):
            if np.isnan(w[k]).any():
                continue
            seen.add(k)
            x, y, h = _fly(x0, y0, h0, word, w[k])
            assert math.hypot(x - x1, y - y1) < 1e-6
            assert abs(math.remainder(h - h1, math.tau)) < 1e-9
    assert seen == set(range(6))  # each word came up, and was right


def test_known_lengths_and_the_shortest_of_the_words():
    # straight ahead; a U-turn onto a lane 2r + 106 m away (two quarter turns and the rest straight);
    # a point right behind: a loop
    x0 = np.zeros(3)
    got = dubins.length(x0, x0, x0, np.array([300.0, 0.0, -10.0]), np.array([0.0, 286.0, 0.0]),
                        np.array([0.0, math.pi, 0.0]), R)
    assert got[0] == 300.0
    assert abs(got[1] - (math.pi * R + 286.0 - 2 * R)) < 1e-6
    assert got[2] > 2 * math.pi * R  # a full turn at least
    assert float(dubins.length(5.0, 7.0, 0.7, 5.0, 7.0, 0.7, R)) < 1e-9  # already there
    assert math.isnan(float(dubins.length(math.nan, 0.0, 0.0, 1.0, 0.0, 0.0, R)))
    rng = np.random.default_rng(4)
    a = rng.uniform(-400, 400, (4, 2000))
    h = rng.uniform(-math.pi, math.pi, (2, 2000))
    lens = dubins.length(a[0], a[1], h[0], a[2], a[3], h[1], R)
    assert (lens >= np.hypot(a[2] - a[0], a[3] - a[1]) - 1e-9).all()  # never shorter than the straight line
    # flown backwards, a path is a path between the poses turned round: the same length
    back = dubins.length(a[2], a[3], h[1] + math.pi, a[0], a[1], h[0] + math.pi, R)
    assert np.allclose(lens, back, atol=1e-6)
    # straight ahead: exactly the distance, whatever the heading (no spurious loop)
    far = rng.uniform(1.0, 500.0, 2000)
    ahead = dubins.length(a[0], a[1], h[0], a[0] + far * np.cos(h[0]), a[1] + far * np.sin(h[0]), h[0], R)
    assert np.allclose(ahead, far, atol=1e-6)


def test_broadcasts_poses_against_goals():
    out = dubins.length(np.zeros((3, 1)), np.zeros((3, 1)), np.zeros((3, 1)), np.array([[100.0, 200.0]]),
                        np.zeros((1, 2)), np.zeros((1, 2)), R)
    assert out.shape == (3, 2) and np.array_equal(out, [[100.0, 200.0]] * 3)


def test_first_turn_flies_the_shortest_path_to_within_a_step():
    # flown in steps of 3.6 m (v T of the paper), the path found turn by turn is about as long
    # as the shortest one, and ends near the goal pose without looping around it
    rng = np.random.default_rng(5)
    ratios = []
    for _ in range(30):
        x0, y0, x1, y1 = rng.uniform(-400, 400, 4)
        h0, h1 = rng.uniform(-math.pi, math.pi, 2)
        best = float(dubins.length(x0, y0, h0, x1, y1, h1, R))
        x, y, h, flown = x0, y0, h0, 0.0
        while not (math.hypot(x - x1, y - y1) < 15 and abs(math.remainder(h - h1, math.tau)) < 0.3):
            u, _ = dubins.first_turn(x, y, h, x1, y1, h1, R, 3.6)
            x, y, h = x + 3.6 * math.cos(h), y + 3.6 * math.sin(h), h + u * 3.6 / R
            flown += 3.6
            assert flown < 2 * best + 100, "it loops"
        ratios.append(flown / best)
    # not shorter than the shortest either, but for where it may stop (15 m, 0.3 rad early)
    assert max(ratios) < 1.1 and np.median(ratios) < 1.01 and min(ratios) > 0.9
