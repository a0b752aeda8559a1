"""The area coverage map (§2.3) as a state-based CRDT, and its delta codec.

Theory of operation
-------------------
A map holds, per grid cell, a *stamp*: ``k + 1`` for the last tick ``k`` at which
the cell was seen (eq. 2), ``0`` for never. Merging is element-wise max (eq. 3,
corrected), a join semilattice: commutative, associative, idempotent.

Deltas (delta-state CRDT, Almeida–Shoker–Baquero): every change bumps the map's
``version`` and records it per cell, so ``delta_since(v)`` is the exact set of cells
whose stamp rose after version ``v``, with their stamps. Merging a delta is merging a
sparse map; replaying all deltas in any order gives the same map as merging the
full maps. A full map is ``delta_since(0)`` (a *keyframe*).

Encoding (``encode_delta``): cells marked in one tick share one stamp and form a
disk, so cells are grouped by stamp and each group is written as row runs
``(row step, first column, length)``. All integers go through msgpack, which stores
small numbers in one byte. Very fragmented deltas (keyframes of a long mission) are
also tried as a zlib-compressed dense grid, and the smaller form is sent. The first
byte names the form. ``decode_delta`` validates everything and raises
:class:`DeltaDecodeError`.
"""

from __future__ import annotations

import hashlib
import zlib
from dataclasses import dataclass

import msgpack
import numpy as np
import numpy.typing as npt

from .errors import DeltaDecodeError

__all__ = ["FORMAT_DENSE", "FORMAT_RUNS", "CoverageMap", "Delta", "decode_delta", "encode_delta"]

FORMAT_RUNS = 0x01
FORMAT_DENSE = 0x02
STAMP_MAX = 2**32 - 1
_DENSE_TRY_BYTES = 1024  # only try the dense form when the runs form exceeds this

IntArray = npt.NDArray[np.int64]
StampArray = npt.NDArray[np.uint32]


@dataclass(frozen=True, slots=True, eq=False)
class Delta:
    """A sparse map: sorted, unique flat ``indices`` and their ``stamps`` (> 0)."""

    indices: IntArray
    stamps: StampArray

    def __len__(self) -> int:
        return int(self.indices.size)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Delta):
            return NotImplemented
        return bool(np.array_equal(self.indices, other.indices) and np.array_equal(self.stamps, other.stamps))

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def empty(cls) -> Delta:
        return cls(np.empty(0, np.int64), np.empty(0, np.uint32))

    @classmethod
    def from_cells(cls, indices: npt.ArrayLike, stamps: npt.ArrayLike) -> Delta:
        """Normalise arbitrary (index, stamp) pairs: keep the max stamp per cell, drop 0."""
        idx = np.asarray(indices, dtype=np.int64).ravel()
        st = np.asarray(stamps, dtype=np.uint32).ravel()
        if idx.size != st.size:
            raise ValueError("indices and stamps differ in length")
        keep = st > 0
        idx, st = idx[keep], st[keep]
        order = np.lexsort((st, idx))
        idx, st = idx[order], st[order]
        last = np.ones(idx.size, dtype=bool)
        last[:-1] = idx[1:] != idx[:-1]  # max stamp is last within each index
        return cls(idx[last], st[last])


class CoverageMap:
    """One UAV's coverage map: stamps per cell plus per-cell change versions."""

    __slots__ = ("_cell_version", "nx", "ny", "stamps", "version")

    def __init__(self, nx: int, ny: int) -> None:
        self.nx = nx
        self.ny = ny
        self.stamps: StampArray = np.zeros(nx * ny, dtype=np.uint32)
        self._cell_version = np.zeros(nx * ny, dtype=np.int64)
        self.version = 0

    def copy(self) -> CoverageMap:
        m = CoverageMap(self.nx, self.ny)
        m.stamps[:] = self.stamps
        m._cell_version[:] = self._cell_version
        m.version = self.version
        return m

    def _raise(self, idx: IntArray, new: StampArray) -> int:
        cur = self.stamps[idx]
        up = new > cur
        if not up.any():
            return 0
        self.version += 1
        sel = idx[up]
        self.stamps[sel] = new[up]
        self._cell_version[sel] = self.version
        return int(sel.size)

    def mark(self, indices: npt.NDArray[np.intp], stamp: int) -> int:
        """Eq. 2: the cells under the sensor were seen at ``stamp``. Returns cells raised."""
        if not 0 < stamp <= STAMP_MAX:
            raise ValueError(f"stamp out of range: {stamp}")
        idx = np.asarray(indices, dtype=np.int64)
        return self._raise(idx, np.full(idx.size, stamp, dtype=np.uint32))

    def merge(self, delta: Delta) -> int:
        """Eq. 3 (corrected): element-wise max with a delta or a full map. Returns cells raised."""
        if len(delta) == 0:
            return 0
        if int(delta.indices[-1]) >= self.stamps.size:
            raise ValueError("delta does not fit this map")
        return self._raise(delta.indices, delta.stamps)

    def merge_map(self, other: CoverageMap) -> int:
        return self.merge(other.full())

    def delta_since(self, version: int) -> Delta:
        idx = np.flatnonzero(self._cell_version > version).astype(np.int64)
        return Delta(idx, self.stamps[idx].copy())

    def full(self) -> Delta:
        idx = np.flatnonzero(self.stamps).astype(np.int64)
        return Delta(idx, self.stamps[idx].copy())

    def digest(self) -> str:
        """A short content hash; equal maps have equal digests."""
        return hashlib.blake2b(self.stamps.tobytes(), digest_size=8).hexdigest()

    def known_cells(self) -> int:
        return int(np.count_nonzero(self.stamps))

    def known_fraction(self) -> float:
        return float(np.count_nonzero(self.stamps)) / self.stamps.size

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CoverageMap):
            return NotImplemented
        return self.nx == other.nx and self.ny == other.ny and bool(np.array_equal(self.stamps, other.stamps))

    __hash__ = None  # type: ignore[assignment]


# --- codec ------------------------------------------------------------------------


def _encode_runs(delta: Delta, nx: int, ny: int) -> bytes:
    order = np.lexsort((delta.indices, delta.stamps))
    i = delta.indices[order]
    s = delta.stamps[order]
    row = i // nx
    col = i - row * nx
    n = i.size
    new_group = np.ones(n, dtype=bool)
    new_group[1:] = s[1:] != s[:-1]
    new_run = new_group.copy()
    new_run[1:] |= (i[1:] != i[:-1] + 1) | (row[1:] != row[:-1])
    starts = np.flatnonzero(new_run)
    lengths = np.diff(np.append(starts, n))
    run_row = row[starts]
    run_group = np.cumsum(new_group)[starts] - 1
    first_in_group = new_group[starts]
    drow = run_row.copy()
    drow[1:] = np.where(first_in_group[1:], run_row[1:], run_row[1:] - run_row[:-1])
    group_stamps = s[new_group]
    nruns = np.bincount(run_group, minlength=group_stamps.size)
    runs = np.column_stack((drow, col[starts], lengths)).ravel()
    body = msgpack.packb([ny, nx, group_stamps.tolist(), nruns.tolist(), runs.tolist()])
    return bytes([FORMAT_RUNS]) + body


def _encode_dense(delta: Delta, nx: int, ny: int) -> bytes:
    grid = np.zeros(nx * ny, dtype="<u4")
    grid[delta.indices] = delta.stamps
    # byte-plane shuffle makes the slowly varying stamps compress well
    planes = grid.view(np.uint8).reshape(-1, 4).T.copy()
    body = msgpack.packb([ny, nx, zlib.compress(planes.tobytes(), 6)])
    return bytes([FORMAT_DENSE]) + body


def encode_delta(delta: Delta, nx: int, ny: int) -> bytes:
    """Lossless, compact binary form of ``delta`` for an ``nx``×``ny`` grid."""
    if len(delta) and int(delta.indices[-1]) >= nx * ny:
        raise ValueError("delta does not fit the grid")
    runs = _encode_runs(delta, nx, ny)
    if len(runs) > _DENSE_TRY_BYTES:
        dense = _encode_dense(delta, nx, ny)
        if len(dense) < len(runs):
            return dense
    return runs


def max_encoded_delta(nx: int, ny: int) -> int:
    """An upper bound of ``len(encode_delta(...))`` for any delta of an nx × ny grid (the dense
    form of the whole grid, incompressible, or the runs form below the dense threshold):
    receivers refuse anything larger before decoding it."""
    return max(_DENSE_TRY_BYTES, 4 * nx * ny + (4 * nx * ny) // 1000 + 64) + 64


def _int_list(value: object, what: str, lo: int, hi: int) -> IntArray:
    if not isinstance(value, list):
        raise DeltaDecodeError(f"{what}: expected a list of integers")
    if not value:
        return np.empty(0, np.int64)
    if set(map(type, value)) != {int}:  # floats, bools, strings, nesting (C-speed check)
        raise DeltaDecodeError(f"{what}: expected a list of integers")
    try:
        arr = np.array(value, dtype=np.int64)
    except OverflowError:
        raise DeltaDecodeError(f"{what}: value out of range [{lo}, {hi}]", f"{what}: value out of range") from None
    if arr.min() < lo or arr.max() > hi:
        raise DeltaDecodeError(f"{what}: value out of range [{lo}, {hi}]", f"{what}: value out of range")
    return arr.astype(np.int64)


def decode_delta(data: bytes, nx: int, ny: int, *, max_bytes: int = 4 * 1024 * 1024) -> Delta:
    """Inverse of :func:`encode_delta`; raises :class:`DeltaDecodeError` on anything malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DeltaDecodeError("delta must be bytes")
    data = bytes(data)
    if not data:
        raise DeltaDecodeError("empty delta")
    if len(data) > max_bytes:
        raise DeltaDecodeError(f"delta of {len(data)} bytes exceeds {max_bytes}", "oversized delta")
    form = data[0]
    try:
        body = msgpack.unpackb(data[1:], raw=False, strict_map_key=True, max_bin_len=max_bytes)
    except Exception as exc:  # msgpack raises several types; all mean "malformed"
        raise DeltaDecodeError(f"not msgpack: {exc}", "not msgpack") from None
    if not isinstance(body, list) or len(body) < 2 or body[0] != ny or body[1] != nx:
        raise DeltaDecodeError(f"grid mismatch: expected header [{ny}, {nx}, ...]", "grid mismatch")
    size = nx * ny
    if form == FORMAT_DENSE:
        if len(body) != 3 or not isinstance(body[2], bytes):
            raise DeltaDecodeError("dense delta: expected [ny, nx, bytes]")
        try:
            raw = zlib.decompressobj().decompress(body[2], 4 * size + 1)
        except zlib.error as exc:
            raise DeltaDecodeError(f"dense delta: {exc}", "dense delta: zlib error") from None
        if len(raw) != 4 * size:
            raise DeltaDecodeError("dense delta: wrong size")
        planes = np.frombuffer(raw, dtype=np.uint8).reshape(4, size)
        grid = np.ascontiguousarray(planes.T).view("<u4").ravel().astype(np.uint32)
        idx = np.flatnonzero(grid).astype(np.int64)
        return Delta(idx, grid[idx])
    if form != FORMAT_RUNS:
        raise DeltaDecodeError(f"unknown delta format 0x{form:02x}", "unknown delta format")
    if len(body) != 5:
        raise DeltaDecodeError("runs delta: expected [ny, nx, stamps, nruns, runs]")
    stamps = _int_list(body[2], "stamps", 1, STAMP_MAX)
    nruns = _int_list(body[3], "nruns", 1, size)
    runs = _int_list(body[4], "runs", 0, max(nx, ny))
    if stamps.size != nruns.size:
        raise DeltaDecodeError("stamps and nruns differ in length")
    total_runs = int(nruns.sum()) if nruns.size else 0
    if runs.size != 3 * total_runs:
        raise DeltaDecodeError("runs length does not match nruns")
    if total_runs == 0:
        return Delta.empty()
    r = runs.reshape(-1, 3)
    drow, col, length = r[:, 0], r[:, 1], r[:, 2]
    if (length < 1).any() or (col + length > nx).any():
        raise DeltaDecodeError("a run leaves its row")
    run_group = np.repeat(np.arange(nruns.size), nruns)
    first = np.zeros(total_runs, dtype=bool)
    first[np.cumsum(nruns)[:-1]] = True
    first[0] = True
    # absolute rows: cumulative sum of row steps, restarted at each group's first run
    csum = np.cumsum(drow)
    base = np.maximum.accumulate(np.where(first, np.arange(total_runs), 0))
    row = csum - (csum[base] - drow[base])
    if (row >= ny).any():
        raise DeltaDecodeError("a run lies below the grid")
    start = row * nx + col
    total = int(length.sum())
    if total > size:
        raise DeltaDecodeError("more cells than the grid holds")
    offsets = np.arange(total) - np.repeat(np.cumsum(length) - length, length)
    idx = np.repeat(start, length) + offsets
    st = np.repeat(stamps[run_group], length).astype(np.uint32)
    order = np.argsort(idx, kind="stable")
    idx, st = idx[order], st[order]
    if idx.size > 1 and (idx[1:] == idx[:-1]).any():
        raise DeltaDecodeError("a cell appears twice")
    return Delta(idx.astype(np.int64), st)
