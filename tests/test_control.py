import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from antiflock_agents.control import (
    boundary_term,
    collision_term,
    decentering_term,
    desired_direction,
    potential,
    selfish_term,
    signed_angle,
    turn_rate,
)
from antiflock_agents.geometry import Circle, Polygon, Rect
from antiflock_agents.params import Params

P = Params()


def test_potential_shape():
    assert potential(0, 50) == pytest.approx(1.0)
    assert potential(50, 50) == pytest.approx(0.0, abs=1e-12)
    assert potential(60, 50) == 0.0
    vals = [potential(z, 50) for z in range(0, 51, 5)]
    assert all(a > b for a, b in itertools.pairwise(vals))


def test_collision_pushes_away_from_a_close_neighbour():
    ex, ey = collision_term((100.0, 100.0), [(120.0, 100.0)], [], P.d_o)
    assert ex < 0 and ey == 0
    assert collision_term((100.0, 100.0), [(200.0, 100.0)], [], P.d_o) == (0.0, 0.0)


def test_collision_pushes_away_from_obstacle_surface():
    c = Circle(500, 500, 90)
    ex, ey = collision_term((500.0, 610.0), [], [c], P.d_o)  # 20 m above the circle
    assert ey > 0 and abs(ex) < 1e-12
    r = Rect(0, 0, 100, 100)
    ex, ey = collision_term((130.0, 50.0), [], [r], P.d_o)
    assert ex > 0 and ey == 0


def test_collision_inside_obstacle_pushes_out():
    r = Rect(0, 0, 100, 100)
    ex, ey = collision_term((95.0, 50.0), [], [r], P.d_o)
    assert ex > 0 and ey == 0
    poly = Polygon(((0, 0), (100, 0), (50, 100)))
    ex, ey = collision_term((50.0, 5.0), [], [poly], P.d_o)
    assert ey < 0


def test_decentering_points_away_from_centroid():
    ex, ey = decentering_term((0.0, 0.0), [(100.0, 0.0), (100.0, 100.0), (100.0, -100.0)], P.d_c)
    assert ex < 0 and abs(ey) < 1e-12
    assert decentering_term((0.0, 0.0), [], P.d_c) == (0.0, 0.0)
    assert decentering_term((0.0, 0.0), [(500.0, 0.0)], P.d_c) == (0.0, 0.0)  # beyond d_c


def test_selfish_points_at_target():
    ex, ey = selfish_term((0.0, 0.0), (3.0, 4.0))
    assert (ex, ey) == pytest.approx((0.6, 0.8))


@pytest.mark.parametrize(("pos", "inward"), [
    ((50.0, 1000.0), (1, 0)),  # left layer
    ((1950.0, 1000.0), (-1, 0)),
    ((1000.0, 40.0), (0, 1)),
    ((1000.0, 1990.0), (0, -1)),
    ((-30.0, 1000.0), (1, 0)),  # outside: corrected sign pushes back in
    ((1000.0, 2050.0), (0, -1)),
])
def test_boundary_term_pushes_inward(pos, inward):
    bx, by = boundary_term(P, pos)
    assert bx * inward[0] + by * inward[1] > 0.5


def test_boundary_term_zero_inside_omega():
    assert boundary_term(P, (1000.0, 1000.0)) == (0.0, 0.0)
    assert boundary_term(P, (151.0, 1849.0)) == (0.0, 0.0)


def test_boundary_off_drops_the_term():
    d = desired_direction(Params(boundary=False), (0, 0), (0, 0), (1, 0), (0, 1))
    assert d == (0.5, 0.0)
    d = desired_direction(P, (0, 0), (0, 0), (1, 0), (0, 1))
    assert d == (0.5, 1.0)


def test_signed_angle_counter_clockwise_positive():
    assert signed_angle(0.0, (0.0, 1.0)) == pytest.approx(math.pi / 2)
    assert signed_angle(0.0, (0.0, -1.0)) == pytest.approx(-math.pi / 2)
    assert signed_angle(math.pi / 2, (1.0, 0.0)) == pytest.approx(-math.pi / 2)
    assert signed_angle(1.0, (0.0, 0.0)) == 0.0


def test_turn_rate_turns_towards_desired_direction():
    # heading east, desired north: turn left (positive w), saturated
    assert turn_rate(P, signed_angle(0.0, (0.0, 1.0))) == P.w_max
    assert turn_rate(P, signed_angle(0.0, (0.0, -1.0))) == -P.w_max
    assert turn_rate(P, 0.05) == pytest.approx(0.05)


@given(st.floats(-1e6, 1e6), st.floats(-10, 10), st.floats(-10, 10))
def test_turn_rate_bounded(theta_scale, dx, dy):
    w = turn_rate(P, signed_angle(theta_scale, (dx, dy)))
    assert abs(w) <= P.w_max
