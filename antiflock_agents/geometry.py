"""Grid geometry, the mission area and obstacles.

The grid has ``ny`` rows and ``nx`` columns; cell ``(r, c)`` has its centre at
``((c + 0.5)·cell, (r + 0.5)·cell)`` and flat index ``r·nx + c``. Obstacles are
circles, axis-aligned rectangles and simple polygons; each knows whether a point is
inside and the nearest point on its surface (eq. 7 reads p_o as that point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from .errors import ConfigError
from .params import Params

__all__ = [
    "Circle",
    "Grid",
    "Obstacle",
    "Polygon",
    "Rect",
    "in_area",
    "in_omega",
    "inward_boundary_direction",
    "obstacle_from_dict",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Grid:
    nx: int
    ny: int
    cell: float
    cx: FloatArray  # flat (ny*nx,) cell-centre x
    cy: FloatArray  # flat (ny*nx,) cell-centre y
    # the last disks asked for (the world and an in-process agent ask for the same one)
    _disks: dict[tuple[float, float, float], npt.NDArray[np.intp]] = field(
        default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_params(cls, p: Params) -> Grid:
        nx, ny = p.nx, p.ny
        xs = (np.arange(nx) + 0.5) * p.cell
        ys = (np.arange(ny) + 0.5) * p.cell
        cx, cy = np.meshgrid(xs, ys)
        cxf = np.ascontiguousarray(cx.ravel())
        cyf = np.ascontiguousarray(cy.ravel())
        cxf.setflags(write=False)
        cyf.setflags(write=False)
        return cls(nx, ny, p.cell, cxf, cyf)

    @property
    def size(self) -> int:
        return self.nx * self.ny

    def disk_indices(self, x: float, y: float, radius: float) -> npt.NDArray[np.intp]:
        """Flat indices of the cells whose centre is strictly within ``radius`` (eq. 2);
        a read-only array."""
        key = (x, y, radius)
        hit = self._disks.get(key)
        if hit is None:
            if len(self._disks) >= 1024:
                self._disks.clear()
            hit = self._disks[key] = self._disk(x, y, radius)
            hit.setflags(write=False)
        return hit

    def _disk(self, x: float, y: float, radius: float) -> npt.NDArray[np.intp]:
        c0 = max(0, math.floor((x - radius) / self.cell - 0.5))
        c1 = min(self.nx - 1, math.ceil((x + radius) / self.cell - 0.5))
        r0 = max(0, math.floor((y - radius) / self.cell - 0.5))
        r1 = min(self.ny - 1, math.ceil((y + radius) / self.cell - 0.5))
        if c0 > c1 or r0 > r1:
            return np.empty(0, dtype=np.intp)
        xs = (np.arange(c0, c1 + 1) + 0.5) * self.cell - x
        ys = (np.arange(r0, r1 + 1) + 0.5) * self.cell - y
        inside = (ys[:, None] ** 2 + xs[None, :] ** 2) < radius * radius
        rr, cc = np.nonzero(inside)
        return (rr + r0) * self.nx + (cc + c0)

    def cell_of(self, x: float, y: float) -> int | None:
        c = math.floor(x / self.cell)
        r = math.floor(y / self.cell)
        if 0 <= c < self.nx and 0 <= r < self.ny:
            return r * self.nx + c
        return None


class Obstacle(Protocol):
    def contains(self, x: float, y: float) -> bool: ...
    def nearest_surface_point(self, x: float, y: float) -> tuple[float, float]: ...
    def contains_many(self, x: FloatArray, y: FloatArray) -> npt.NDArray[np.bool_]: ...
    def to_dict(self) -> dict[str, object]: ...


@dataclass(frozen=True, slots=True)
class Circle:
    cx: float
    cy: float
    r: float

    def __post_init__(self) -> None:
        if not (self.r > 0 and math.isfinite(self.r)):
            raise ConfigError("obstacle.r", f"must be a finite number > 0, got {self.r!r}")
        _coord(self.cx, "obstacle.center")
        _coord(self.cy, "obstacle.center")
        _coord(self.r, "obstacle.radius")

    def contains(self, x: float, y: float) -> bool:
        return math.hypot(x - self.cx, y - self.cy) < self.r

    def contains_many(self, x: FloatArray, y: FloatArray) -> npt.NDArray[np.bool_]:
        return np.asarray((x - self.cx) ** 2 + (y - self.cy) ** 2 < self.r * self.r)

    def nearest_surface_point(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self.cx, y - self.cy
        d = math.hypot(dx, dy)
        if d == 0.0:  # centre: every surface point is nearest; pick +x deterministically
            return self.cx + self.r, self.cy
        return self.cx + dx / d * self.r, self.cy + dy / d * self.r

    def to_dict(self) -> dict[str, object]:
        return {"type": "circle", "center": [self.cx, self.cy], "radius": self.r}


@dataclass(frozen=True, slots=True)
class Rect:
    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def __post_init__(self) -> None:
        for v, corner in ((self.xmin, "min"), (self.ymin, "min"), (self.xmax, "max"), (self.ymax, "max")):
            _coord(v, f"obstacle.{corner}")  # built from a centre and a size, a corner can overflow
        if not (self.xmax > self.xmin and self.ymax > self.ymin):
            raise ConfigError("obstacle", f"rectangle needs xmax > xmin and ymax > ymin, got {self}")

    @classmethod
    def centred(cls, cx: float, cy: float, w: float, h: float) -> Rect:
        return cls(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)

    def contains(self, x: float, y: float) -> bool:
        return self.xmin < x < self.xmax and self.ymin < y < self.ymax

    def contains_many(self, x: FloatArray, y: FloatArray) -> npt.NDArray[np.bool_]:
        return np.asarray((x > self.xmin) & (x < self.xmax) & (y > self.ymin) & (y < self.ymax))

    def nearest_surface_point(self, x: float, y: float) -> tuple[float, float]:
        if not self.contains(x, y):
            return min(max(x, self.xmin), self.xmax), min(max(y, self.ymin), self.ymax)
        # inside: project onto the nearest side
        gaps = (x - self.xmin, self.xmax - x, y - self.ymin, self.ymax - y)
        k = gaps.index(min(gaps))
        return ((self.xmin, y), (self.xmax, y), (x, self.ymin), (x, self.ymax))[k]

    def to_dict(self) -> dict[str, object]:
        return {"type": "rect", "min": [self.xmin, self.ymin], "max": [self.xmax, self.ymax]}


@dataclass(frozen=True, slots=True)
class Polygon:
    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        if len(self.vertices) < 3:
            raise ConfigError("obstacle.vertices", "a polygon needs at least 3 vertices")
        for i, (x, y) in enumerate(self.vertices):
            _coord(x, f"obstacle.vertices[{i}]")
            _coord(y, f"obstacle.vertices[{i}]")

    def _edges(self) -> list[tuple[float, float, float, float]]:
        v = self.vertices
        return [(v[i][0], v[i][1], v[(i + 1) % len(v)][0], v[(i + 1) % len(v)][1]) for i in range(len(v))]

    def contains(self, x: float, y: float) -> bool:
        return bool(self.contains_many(np.array([x]), np.array([y]))[0])

    def contains_many(self, x: FloatArray, y: FloatArray) -> npt.NDArray[np.bool_]:
        inside = np.zeros(np.shape(x), dtype=bool)
        for x1, y1, x2, y2 in self._edges():  # even-odd ray casting
            crosses = (y1 > y) != (y2 > y)
            with np.errstate(divide="ignore", invalid="ignore"):
                xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            inside ^= crosses & (x < xi)
        return inside

    def nearest_surface_point(self, x: float, y: float) -> tuple[float, float]:
        best = (math.inf, x, y)
        for x1, y1, x2, y2 in self._edges():
            ex, ey = x2 - x1, y2 - y1
            L2 = ex * ex + ey * ey
            t = 0.0 if L2 == 0 else min(1.0, max(0.0, ((x - x1) * ex + (y - y1) * ey) / L2))
            px, py = x1 + t * ex, y1 + t * ey
            d = math.hypot(x - px, y - py)
            if d < best[0]:
                best = (d, px, py)
        return best[1], best[2]

    def to_dict(self) -> dict[str, object]:
        return {"type": "polygon", "vertices": [list(v) for v in self.vertices]}


MAX_VERTICES = 1000  # of one polygon obstacle
COORD_MAX = 1e8  # |coordinate| bound, m


def _coord(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > COORD_MAX:
        raise ConfigError(where, f"must be a finite number (|x| <= {COORD_MAX:g}), got {v!r:.40}")
    return float(v)


def _pair(v: object, where: str) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(where, f"must be a list of 2 numbers, got {v!r:.60}")
    return _coord(v[0], where), _coord(v[1], where)


def obstacle_from_dict(d: object, where: str = "obstacle") -> Circle | Rect | Polygon:
    """Inverse of ``to_dict`` (recordings, the resolved scenario from a file or the wire),
    checked field by field: a wrong or missing value is a ``ConfigError`` naming it."""
    if not isinstance(d, dict):
        raise ConfigError(where, "must be an object")
    kind = d.get("type")
    fields = {"circle": {"type", "center", "radius"}, "rect": {"type", "min", "max"},
              "polygon": {"type", "vertices"}}.get(str(kind))
    if fields is None:
        raise ConfigError(f"{where}.type", f"must be circle, rect or polygon, got {kind!r:.40}")
    if set(d) != fields:
        raise ConfigError(where, f"a {kind} has exactly the fields {', '.join(sorted(fields))}")
    if kind == "circle":
        cx, cy = _pair(d["center"], f"{where}.center")
        return Circle(cx, cy, _coord(d["radius"], f"{where}.radius"))
    if kind == "rect":
        lo, hi = _pair(d["min"], f"{where}.min"), _pair(d["max"], f"{where}.max")
        return Rect(lo[0], lo[1], hi[0], hi[1])
    verts = d["vertices"]
    if not isinstance(verts, list) or not 3 <= len(verts) <= MAX_VERTICES:
        raise ConfigError(f"{where}.vertices", f"must be a list of 3 to {MAX_VERTICES} [x, y] points")
    return Polygon(tuple(_pair(v, f"{where}.vertices[{i}]") for i, v in enumerate(verts)))


def in_area(p: Params, x: float, y: float) -> bool:
    return 0.0 <= x <= p.area_w and 0.0 <= y <= p.area_h


def in_omega(p: Params, x: float, y: float) -> bool:
    """Inside the geofence Ω: the mission area shrunk by the pre-control layer (§3.3)."""
    return p.layer <= x <= p.area_w - p.layer and p.layer <= y <= p.area_h - p.layer


def inward_boundary_direction(p: Params, x: float, y: float) -> tuple[float, float]:
    """Unit vector from the nearest point of the area's boundary, pointing into the area.

    Inside the area this is (p_i − p_b)/‖·‖ of eq. 15; outside it is the corrected
    (p_b − p_i)/‖·‖ (the printed sign points out)."""
    if in_area(p, x, y):
        gaps = (x, p.area_w - x, y, p.area_h - y)
        k = gaps.index(min(gaps))
        return ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))[k]
    bx, by = min(max(x, 0.0), p.area_w), min(max(y, 0.0), p.area_h)
    dx, dy = bx - x, by - y
    d = math.hypot(dx, dy)
    return dx / d, dy / d
