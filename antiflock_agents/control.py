"""The anti-flocking control law (§3.1, §3.3): eqs. 5–11, 15, 16.

Every function is pure scalar math on plain floats (``math``, not numpy: one UAV's
control terms are a handful of vectors, and numpy scalars would cost more than they
save). Vectors are ``(x, y)`` tuples.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from .geometry import Obstacle, in_omega, inward_boundary_direction
from .params import Params

__all__ = [
    "Vec",
    "boundary_term",
    "collision_term",
    "decentering_term",
    "desired_direction",
    "potential",
    "selfish_term",
    "signed_angle",
    "turn_rate",
]

Vec = tuple[float, float]
ZERO: Vec = (0.0, 0.0)


def potential(z: float, d: float) -> float:
    """Eq. 8: s(z, d) = 1 + cos(π(z + d)/(2d)) on [0, d], else 0. s(0)=1, s(d)=0."""
    if z < 0.0 or z > d:
        return 0.0
    return 1.0 + math.cos(math.pi * (z + d) / (2.0 * d))


def _unit(dx: float, dy: float) -> Vec:
    n = math.hypot(dx, dy)
    if n == 0.0:
        return ZERO
    return dx / n, dy / n


def collision_term(p: Vec, others: Iterable[Vec], obstacles: Sequence[Obstacle], d_o: float) -> Vec:
    """Eq. 7: repulsion from neighbours and obstacles closer than d_o.

    For an obstacle p_o is the nearest point of its surface. Inside an obstacle that
    point lies outwards, so the push is towards it at full strength s(0) = 1 (the
    paper does not cover this case). A coincident neighbour has no direction and is
    skipped."""
    ex = ey = 0.0
    px, py = p
    for ox, oy in others:
        dx, dy = px - ox, py - oy
        z = math.hypot(dx, dy)
        if 0.0 < z < d_o:
            s = potential(z, d_o)
            ex += s * dx / z
            ey += s * dy / z
    for ob in obstacles:
        sx, sy = ob.nearest_surface_point(px, py)
        dx, dy = px - sx, py - sy
        z = math.hypot(dx, dy)
        if ob.contains(px, py):
            if z > 0.0:
                ex -= dx / z
                ey -= dy / z
        elif 0.0 < z < d_o:
            s = potential(z, d_o)
            ex += s * dx / z
            ey += s * dy / z
    return ex, ey


def decentering_term(p: Vec, neighbours: Sequence[Vec], d_c: float) -> Vec:
    """Eq. 9: away from the neighbours' centroid, weighted by s(‖p − p_c‖, d_c)."""
    if not neighbours:
        return ZERO
    n = len(neighbours)
    cx = sum(q[0] for q in neighbours) / n
    cy = sum(q[1] for q in neighbours) / n
    dx, dy = p[0] - cx, p[1] - cy
    z = math.hypot(dx, dy)
    if z == 0.0:
        return ZERO
    s = potential(z, d_c)
    return s * dx / z, s * dy / z


def selfish_term(p: Vec, target: Vec) -> Vec:
    """Eq. 10: unit vector towards the target cell."""
    return _unit(target[0] - p[0], target[1] - p[1])


def boundary_term(params: Params, p: Vec) -> Vec:
    """Eq. 15 (sign corrected outside the area): zero inside Ω; in the pre-control layer
    or outside, q_m towards the area's centre plus q_b away from the nearest boundary
    point, inwards."""
    px, py = p
    if in_omega(params, px, py):
        return ZERO
    mx, my = _unit(params.area_w / 2 - px, params.area_h / 2 - py)
    bx, by = inward_boundary_direction(params, px, py)
    return params.q_m * mx + params.q_b * bx, params.q_m * my + params.q_b * by


def desired_direction(params: Params, eta_o: Vec, eta_c: Vec, eta_s: Vec, eta_b: Vec) -> Vec:
    """Eq. 16 (eq. 11 when boundary processing is off)."""
    kb = params.k_b if params.boundary else 0.0
    return (params.k_o * eta_o[0] + params.k_c * eta_c[0] + params.k_s * eta_s[0] + kb * eta_b[0],
            params.k_o * eta_o[1] + params.k_c * eta_c[1] + params.k_s * eta_s[1] + kb * eta_b[1])


def signed_angle(phi: float, d: Vec) -> float:
    """Eq. 5, sign corrected: the angle from the heading η = (cos φ, sin φ) to ``d``,
    counter-clockwise positive, in (−π, π]. Zero for a zero vector."""
    dx, dy = d
    if dx == 0.0 and dy == 0.0:
        return 0.0
    c, s = math.cos(phi), math.sin(phi)
    return math.atan2(c * dy - s * dx, c * dx + s * dy)


def turn_rate(params: Params, theta: float) -> float:
    """Eq. 6: w = clamp(k_w θ, −w_max, w_max)."""
    w = params.k_w * theta
    if w > params.w_max:
        return params.w_max
    if w < -params.w_max:
        return -params.w_max
    return w
