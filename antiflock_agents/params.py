"""Mission and algorithm parameters: one typed, frozen, validated record.

Values are the paper's (§4) where it states them and documented defaults where it does
not (``w_max``, ``k_w``, ``d_o``, ``d_c``, the pre-control layer width: docs/algorithm.md,
"Parameters the paper does not state"). Every field carries its constraint; :class:`Params` validates on
construction, so a wrong value is reported as ``ConfigError("k_s", "...")``; the settings
schema (deploy/settings.py) reads ``NAME=VALUE`` text and scenario tables into it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError

__all__ = ["PAPER", "Params"]


#: every parameter's upper bound unless it names its own: far beyond any mission (metres,
#: seconds, gains), small enough that nothing computed from it overflows
MAX_PARAM = 1e7


def _f(default: float, lo: float | None = None, hi: float = MAX_PARAM, *,
       lo_open: bool = False, doc: str = "") -> Any:
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc})


@dataclass(frozen=True, slots=True)
class Params:
    # mission (paper §4)
    area_w: float = _f(2000.0, 0.0, lo_open=True, doc="mission area width L, m")
    area_h: float = _f(2000.0, 0.0, lo_open=True, doc="mission area height W, m")
    cell: float = _f(25.0, 0.0, lo_open=True, doc="grid cell side, m")
    v: float = _f(18.0, 0.0, lo_open=True, doc="constant speed, m/s")
    T: float = _f(0.2, 0.0, lo_open=True, doc="time step, s")
    Rc: float = _f(400.0, 0.0, lo_open=True, doc="communication range, m")
    Rs: float = _f(150.0, 0.0, lo_open=True, doc="sensor radius, m")
    # anti-flocking gains (eqs. 4, 16)
    k_o: float = _f(0.8, 0.0, doc="collision-avoidance gain")
    k_c: float = _f(0.4, 0.0, doc="decentering gain")
    k_s: float = _f(0.5, 0.0, doc="selfishness gain")
    k_b: float = _f(1.0, 0.0, doc="boundary pre-control gain")
    # benefit function (eq. 12)
    rho: float = _f(0.2, 0.0, 1.0, lo_open=True, doc="benefit floor ρ")
    alpha: float = _f(0.04, 0.0, doc="distance-to-self decay α, 1/m")
    beta: float = _f(0.01, 0.0, doc="distance-to-previous-target decay β, 1/m")
    # boundary pre-control (eq. 15)
    q_m: float = _f(0.6, 0.0, doc="attraction to the area centre")
    q_b: float = _f(0.8, 0.0, doc="repulsion from the boundary")
    boundary: bool = field(default=True, metadata={"doc": "boundary processing on (eq. 16) or off (eq. 11)"})
    layer: float = _f(150.0, 0.0, doc="pre-control layer width; Ω is the area shrunk by it, m")
    # not stated in the paper (docs/algorithm.md, "Parameters the paper does not state")
    w_max: float = _f(0.2, 0.0, lo_open=True, doc="turn-rate bound, rad/s")
    k_w: float = _f(1.0, 0.0, lo_open=True, doc="turn-rate gain, 1/s (eq. 6)")
    d_o: float = _f(50.0, 0.0, lo_open=True, doc="safety distance to UAVs and obstacles, m (eq. 7)")
    d_c: float = _f(400.0, 0.0, lo_open=True, doc="decentering threshold, m (eq. 9)")
    # safety (the "safe" option of the anti-flocking policy; docs/safety.md)
    safe: bool = field(default=False, metadata={"doc": "keep an escape turning circle clear (wraps any policy)"})
    clearance: float = _f(10.0, 0.0, doc="safe: minimum distance kept from obstacles, m")
    separation: float = _f(30.0, 0.0, doc="minimum pair distance; closer is a separation violation, m")
    duplicate_window: float = _f(60.0, 0.0, doc="duplicated coverage (a metric, docs/outputs.md): a cell entering a "
                                                "sensor disk that a UAV sensed this recently is sensed again, s")
    safe_hold: float = _f(3.0, 0.0, doc="safe: how long a silent neighbour still counts, its margin growing, s")
    # agent runtime
    payload_cap: float = _f(512.0, 0.0, 65536.0, doc="largest custom payload a UAV may broadcast per tick, bytes "
                                                    "(msgpack-encoded; docs/api.md)")
    neighbour_hold: float = _f(1.0, 0.0, doc="how long a heard beacon keeps a neighbour in N_i, s")
    peer_forget: float = _f(30.0, 0.0, lo_open=True, doc="silence after which a peer's sync state is dropped, s")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ConfigError(f.name, f"must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f.name, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f.name, f"must be finite, got {value!r}")
            lo, hi, lo_open = f.metadata["lo"], f.metadata["hi"], f.metadata["lo_open"]
            if lo is not None and (value <= lo if lo_open else value < lo):
                raise ConfigError(f.name, f"must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
            if hi is not None and value > hi:
                raise ConfigError(f.name, f"must be <= {hi:g}, got {value:g}")
            object.__setattr__(self, f.name, float(value))
        if not self.payload_cap.is_integer():
            raise ConfigError("payload_cap", f"must be a whole number of bytes, got {self.payload_cap:g}")
        if self.cell > min(self.area_w, self.area_h):
            raise ConfigError("cell", f"must not exceed the area's sides, got {self.cell:g}")
        if not max(self.area_w, self.area_h) / self.cell < 1e15:  # also an infinite quotient: no grid of cells
            raise ConfigError("cell", f"is too small for the area, got {self.cell:g}")
        if 2 * self.layer >= min(self.area_w, self.area_h):
            raise ConfigError("layer", f"leaves no inner region Ω in a {self.area_w:g}×{self.area_h:g} area")

    # derived, cheap
    @property
    def nx(self) -> int:
        return math.ceil(self.area_w / self.cell - 1e-9)

    @property
    def ny(self) -> int:
        return math.ceil(self.area_h / self.cell - 1e-9)

    @property
    def step_len(self) -> float:
        return self.v * self.T

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def describe(cls) -> dict[str, tuple[Any, str]]:
        """name → (default, documentation), for ``--help`` and the docs."""
        return {f.name: (f.default, f.metadata.get("doc", "")) for f in dataclasses.fields(cls)}

    def replace(self, **changes: Any) -> Params:
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            raise ConfigError(unknown[0], f"unknown parameter (known: {', '.join(self.names())})")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PAPER = Params()
