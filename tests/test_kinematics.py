import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim_world.kinematics import step_unicycle

V, T, WMAX = 18.0, 0.2, 0.2


def test_straight_motion_is_exact():
    x, y, phi = np.array([0.0]), np.array([0.0]), np.array([math.radians(30)])
    for _ in range(100):
        x, y, phi = step_unicycle(x, y, phi, np.zeros(1), V, T, WMAX)
    assert x[0] == pytest.approx(100 * V * T * math.cos(math.radians(30)), rel=1e-12)
    assert y[0] == pytest.approx(100 * V * T * math.sin(math.radians(30)), rel=1e-12)


def test_constant_turn_follows_the_discrete_closed_form():
    """Eq. 1 with constant w: p_k = p_0 + vT Σ_{j<k} (cos(φ0 + jTw), sin(φ0 + jTw)), whose
    points lie on a circle of radius vT / (2 sin(Tw/2))."""
    w = 0.15
    x, y, phi = np.zeros(1), np.zeros(1), np.zeros(1)
    pts = []
    for k in range(1, 200):
        x, y, phi = step_unicycle(x, y, phi, np.array([w]), V, T, WMAX)
        j = np.arange(k)
        assert x[0] == pytest.approx(V * T * np.cos(j * T * w).sum(), abs=1e-9)
        assert y[0] == pytest.approx(V * T * np.sin(j * T * w).sum(), abs=1e-9)
        pts.append((x[0], y[0]))
    R = V * T / (2 * math.sin(T * w / 2))
    # centre of that circle: perpendicular bisector construction from p0 and p1
    cx, cy = V * T / 2, V * T / 2 / math.tan(T * w / 2)
    for px, py in pts:
        assert math.hypot(px - cx, py - cy) == pytest.approx(R, rel=1e-9)


@given(st.floats(-100, 100))
def test_turn_rate_is_clamped(w):
    _, _, phi = step_unicycle(np.zeros(1), np.zeros(1), np.zeros(1), np.array([w]), V, T, WMAX)
    assert abs(phi[0]) <= T * WMAX + 1e-15


def test_stopped_uavs_keep_their_pose():
    x, y, _phi = step_unicycle(np.array([1.0, 2.0]), np.array([1.0, 2.0]), np.zeros(2), np.zeros(2), V, T, WMAX,
                              np.array([True, False]))
    assert x[1] == 2.0 and y[1] == 2.0 and x[0] > 1.0
