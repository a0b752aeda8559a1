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
small numbers in one byte. A delta of many cells (the relays of a dense swarm, keyframes
of a long mission) is sent dense instead: each cell's age against the delta's newest
stamp, in one, two or four bytes, as runs of equal ages (the fresh disks of a swarm are
long runs along the rows) or, for a fragmented delta whose runs would take more bytes,
age by age; zlib-compressed (a delta whose row runs come out large is tried that way too,
and the smaller form is sent). The first byte names the form. ``decode_delta`` validates everything and raises
:class:`DeltaDecodeError`.
"""

from __future__ import annotations

import hashlib
import zlib
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from .errors import DeltaDecodeError

__all__ = ["FORMAT_AGES", "FORMAT_AGE_RUNS", "FORMAT_RUNS", "CoverageMap", "Delta", "DeltaDecoder", "decode_delta",
           "encode_delta"]

FORMAT_RUNS = 0x01
FORMAT_AGES = 0x03
FORMAT_AGE_RUNS = 0x04
RUN_MAX = 255  # the longest run of one age in FORMAT_AGE_RUNS, its length in one byte (longer ones are split)
STAMP_MAX = 2**32 - 1
_DENSE_TRY_BYTES = 1024  # only try the dense form when the runs form exceeds this

IntArray = npt.NDArray[np.int64]
StampArray = npt.NDArray[np.uint32]


class Delta:
    """A sparse map: sorted, unique flat ``indices`` and their ``stamps`` (> 0). Not to be
    changed once made. A delta decoded from the dense form is kept as the dense array of
    stamps it arrives as (:meth:`from_grid`): merging needs only that, and its cells are
    found the first time somebody asks for ``indices`` or ``stamps``."""

    __slots__ = ("_grid", "_indices", "_n", "_stamps")

    def __init__(self, indices: IntArray, stamps: StampArray) -> None:
        self._indices: IntArray | None = indices
        self._stamps: StampArray | None = stamps
        self._grid: StampArray | None = None
        self._n = int(indices.size)

    @classmethod
    def from_grid(cls, grid: StampArray, count: int) -> Delta:
        """The delta of the cells of ``grid`` that are not 0 (``count`` of them); ``grid``
        is kept, read-only."""
        d = cls.__new__(cls)
        grid.setflags(write=False)
        d._grid, d._indices, d._stamps, d._n = grid, None, None, int(count)
        return d

    def _cells(self) -> None:
        g = self._grid
        assert g is not None
        idx = np.flatnonzero(g)
        st = g[idx]
        idx.setflags(write=False)
        st.setflags(write=False)
        self._indices, self._stamps = idx, st

    @property
    def indices(self) -> IntArray:
        if self._indices is None:
            self._cells()
        assert self._indices is not None
        return self._indices

    @property
    def stamps(self) -> StampArray:
        if self._stamps is None:
            self._cells()
        assert self._stamps is not None
        return self._stamps

    def fits(self, size: int) -> bool:
        """Every cell's index is below ``size``."""
        if self._grid is not None and self._grid.size <= size:
            return True
        return not self._n or int(self.indices[-1]) < size

    def as_grid(self, size: int) -> StampArray:
        """The delta as a dense, read-only array of ``size`` stamps (0: not in it); made
        once per delta (a delta shared by many receivers is spread once)."""
        g = self._grid
        if g is None or g.size != size:
            g = np.zeros(size, dtype=np.uint32)
            g[self.indices] = self.stamps
            g.setflags(write=False)
            self._grid = g
        return g

    def __len__(self) -> int:
        return self._n

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Delta):
            return NotImplemented
        return bool(np.array_equal(self.indices, other.indices) and np.array_equal(self.stamps, other.stamps))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Delta({self._n} cells)"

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
        return self.merge_many([delta])

    def merge_many(self, deltas: list[Delta]) -> int:
        """Merge several deltas at once (the same map as merging them one by one, in any
        order: max is commutative). Returns cells raised."""
        deltas = [d for d in deltas if len(d)]
        if not deltas:
            return 0
        size = self.stamps.size
        for d in deltas:
            if not d.fits(size):
                raise ValueError("delta does not fit this map")
        if len(deltas) == 1 and deltas[0]._grid is None:
            return self._raise(deltas[0].indices, deltas[0].stamps)
        inc = np.zeros(size, dtype=np.uint32)
        for d in deltas:
            if d._grid is not None or len(d) > size // 16:  # large: element-wise max over the grid is cheaper
                np.maximum(inc, d.as_grid(size), out=inc)
            else:
                cur = inc[d.indices]
                np.maximum(cur, d.stamps, out=cur)
                inc[d.indices] = cur
        up = inc > self.stamps
        raised = int(np.count_nonzero(up))
        if not raised:
            return 0
        self.version += 1
        np.copyto(self.stamps, inc, where=up)
        np.copyto(self._cell_version, self.version, where=up)
        return raised

    def merge_map(self, other: CoverageMap) -> int:
        return self.merge(other.full())

    def delta_since(self, version: int) -> Delta:
        changed = self._cell_version > version
        count = int(np.count_nonzero(changed))
        if count > self.stamps.size // 8:  # sent in the dense form, which is made from the grid
            return Delta.from_grid(self.stamps * changed, count)
        idx = np.flatnonzero(changed).astype(np.int64, copy=False)
        return Delta(idx, self.stamps[idx])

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
    i, s = delta.indices, delta.stamps
    n = i.size
    if n > 1 and s.min() != s.max():  # group by stamp; indices are sorted, so a stable sort keeps them so
        order = np.argsort(s, kind="stable")
        i, s = i[order], s[order]
    row = i // nx
    col = i - row * nx
    new_group = np.empty(n, dtype=bool)
    new_run = np.empty(n, dtype=bool)
    if n:
        new_group[0] = new_run[0] = True
        np.not_equal(s[1:], s[:-1], out=new_group[1:])
        np.not_equal(i[1:], i[:-1] + 1, out=new_run[1:])
        new_run[1:] |= row[1:] != row[:-1]
        new_run |= new_group
    starts = np.flatnonzero(new_run)
    ends = np.empty(starts.size, dtype=np.int64)
    ends[:-1] = starts[1:]
    ends[-1:] = n
    run_row = row[starts]
    first_in_group = new_group[starts]
    runs = np.empty((starts.size, 3), dtype=np.int64)
    runs[:, 0] = run_row
    runs[1:, 0] -= np.where(first_in_group[1:], 0, run_row[:-1])
    runs[:, 1] = col[starts]
    runs[:, 2] = ends - starts
    group_first = np.flatnonzero(first_in_group)  # the first run of each group
    nruns = np.diff(np.append(group_first, starts.size))
    body = msgpack.packb([ny, nx, s[new_group].tolist(), nruns.tolist(), runs.ravel().tolist()])
    return bytes([FORMAT_RUNS]) + body


def _against_top(top: int, a: npt.NDArray[np.unsignedinteger], present: npt.NDArray[np.bool_]) -> StampArray:
    """``top + 1 − a`` where ``present``, 0 elsewhere, as uint32: a stamp from its age or an
    age from its stamp (both in [1, top] for ``a`` in [1, top]). Where ``a`` is 0 the sum is
    top + 1, or 0 wrapped when top is the largest stamp: zeroed either way."""
    out = np.subtract(np.uint32(top), a, dtype=np.uint32)
    out += np.uint32(1)
    np.multiply(out, present, out=out)
    return out


def _planes(a: npt.NDArray[np.unsignedinteger], width: int) -> bytes:
    """``a`` as ``width``-byte little-endian integers, byte planes shuffled (all first bytes,
    then all second bytes, …)."""
    if width == 1:
        return a.astype(np.uint8).tobytes()
    return a.astype(f"<u{width}").view(np.uint8).reshape(-1, width).T.tobytes()


def _unplanes(raw: bytes, n: int, width: int) -> npt.NDArray[np.unsignedinteger]:
    """Inverse of :func:`_planes` for ``n`` integers (``raw`` holds exactly n·width bytes)."""
    b = np.frombuffer(raw, dtype=np.uint8)
    return b if width == 1 else b.reshape(width, n).T.copy().view(f"<u{width}").ravel()


def _encode_ages(delta: Delta, nx: int, ny: int) -> bytes:
    """The dense forms: every cell's age against the delta's newest stamp (1 for the newest,
    0 for "not in the delta"), in the fewest bytes that hold the oldest, zlib-compressed —
    as runs of equal ages (a run's age, then its length), or, when the runs come to 15–25 %
    of the cells or more (a fragmented map: past that, measured on the deltas of runs at N =
    30 to 200 with and without loss, zlib makes the ages the smaller), as the ages one by one.
    Runs and the oldest age are found on the stamps (the same runs), the ages of the cells
    worked out only for the second form."""
    size = nx * ny
    g = delta.as_grid(size)
    top = int(g.max())
    change = np.empty(size, dtype=bool)
    change[:1] = True
    np.not_equal(g[1:], g[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    run_stamps = g[starts]
    values = _against_top(top, run_stamps, run_stamps != 0)  # each run's age, in [0, top]
    oldest = int(values.max())
    width = 1 if oldest < 1 << 8 else 2 if oldest < 1 << 16 else 4
    if 20 * starts.size * (width + 1) >= 6 * size * width:
        ages = _against_top(top, g, g != 0)
        body = msgpack.packb([ny, nx, top, width, zlib.compress(_planes(ages, width), 6)])
        return bytes([FORMAT_AGES]) + body
    lengths = np.empty_like(starts)
    np.subtract(starts[1:], starts[:-1], out=lengths[:-1])
    lengths[-1] = size - starts[-1]
    if int(lengths.max()) > RUN_MAX:  # a longer run is sent as several of one age
        pieces = (lengths + (RUN_MAX - 1)) // RUN_MAX
        values = np.repeat(values, pieces)
        tail = lengths - (pieces - 1) * RUN_MAX
        lengths = np.full(values.size, RUN_MAX, np.int64)
        lengths[np.cumsum(pieces) - 1] = tail
    raw = _planes(values, width) + lengths.astype(np.uint8).tobytes()
    body = msgpack.packb([ny, nx, top, width, int(values.size), zlib.compress(raw, 6)])
    return bytes([FORMAT_AGE_RUNS]) + body


def encode_delta(delta: Delta, nx: int, ny: int) -> bytes:
    """Lossless, compact binary form of ``delta`` for an ``nx``×``ny`` grid: row runs, or
    the dense form for a delta of many cells (or whose runs come out large)."""
    if not delta.fits(nx * ny):
        raise ValueError("delta does not fit the grid")
    if len(delta) > (nx * ny) // 8:
        return _encode_ages(delta, nx, ny)
    runs = _encode_runs(delta, nx, ny)
    if len(runs) > _DENSE_TRY_BYTES:
        dense = _encode_ages(delta, nx, ny)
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


def _dense_header(body: list[Any], n: int) -> tuple[int, int]:
    """``top`` and ``width`` of a dense form's ``body`` of ``n`` fields, checked."""
    if len(body) != n or not isinstance(body[-1], bytes):
        raise DeltaDecodeError(f"dense delta: expected [ny, nx, top, width, {'nruns, ' if n == 6 else ''}bytes]")
    top, width = body[2], body[3]
    if type(top) is not int or not 1 <= top <= STAMP_MAX:
        raise DeltaDecodeError(f"dense delta: top stamp not an integer in [1, {STAMP_MAX}]",
                               "dense delta: bad top stamp")
    if type(width) is not int or width not in (1, 2, 4):
        raise DeltaDecodeError("dense delta: width not 1, 2 or 4")
    return top, width


def _inflate(blob: bytes, size: int) -> bytes:
    """``blob`` decompressed, or a :class:`DeltaDecodeError` if it is not exactly ``size``
    bytes (it is never inflated beyond one byte more)."""
    try:
        raw = zlib.decompressobj().decompress(blob, size + 1)
    except zlib.error as exc:
        raise DeltaDecodeError(f"dense delta: {exc}", "dense delta: zlib error") from None
    if len(raw) != size:
        raise DeltaDecodeError("dense delta: wrong size")
    return raw


def _from_ages(ages: npt.NDArray[np.unsignedinteger], top: int) -> Delta:
    present = ages != 0
    count = int(np.count_nonzero(present))
    if not count:
        return Delta.empty()
    if int(ages.max()) > top:
        raise DeltaDecodeError("dense delta: an age older than the first tick", "dense delta: bad age")
    return Delta.from_grid(_against_top(top, ages, present), count)  # a stamp is top + 1 − age


def _decode_age_runs(body: list[Any], size: int) -> Delta:
    top, width = _dense_header(body, 6)
    nruns = body[4]
    if type(nruns) is not int or not (1 if size else 0) <= nruns <= size:
        raise DeltaDecodeError("dense delta: run count not an integer in [1, cells]", "dense delta: bad run count")
    raw = _inflate(body[5], nruns * (width + 1))
    values = _unplanes(raw[:nruns * width], nruns, width)
    lengths = np.frombuffer(raw, dtype=np.uint8, offset=nruns * width)
    if not nruns:
        return Delta.empty()
    if not lengths.all() or int(lengths.sum(dtype=np.int64)) != size:
        raise DeltaDecodeError("dense delta: runs that do not cover the grid once", "dense delta: bad runs")
    if int(values.max()) > top:
        raise DeltaDecodeError("dense delta: an age older than the first tick", "dense delta: bad age")
    grid = np.repeat(_against_top(top, values, values != 0), lengths)
    count = int(np.count_nonzero(grid))
    return Delta.from_grid(grid, count) if count else Delta.empty()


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
    if form == FORMAT_AGES:
        top, width = _dense_header(body, 5)
        return _from_ages(_unplanes(_inflate(body[4], width * size), size, width), top)
    if form == FORMAT_AGE_RUNS:
        return _decode_age_runs(body, size)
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


class DeltaDecoder:
    """:func:`decode_delta` for one grid, remembering what it decoded: the same bytes heard
    by many receivers (every UAV of the single-process engine shares one decoder) are
    decoded once. The arrays it returns are read-only; a malformed delta is remembered as
    its error. Bounded: past ``capacity`` entries it forgets everything."""

    __slots__ = ("_memo", "capacity", "max_bytes", "nx", "ny")

    def __init__(self, nx: int, ny: int, *, max_bytes: int = 4 * 1024 * 1024, capacity: int = 4096) -> None:
        self.nx, self.ny, self.max_bytes, self.capacity = nx, ny, max_bytes, capacity
        self._memo: dict[bytes, tuple[Delta, int] | tuple[str, str]] = {}

    def decode(self, data: bytes) -> tuple[Delta, int]:
        """The delta and its largest stamp (0 when empty); raises :class:`DeltaDecodeError`."""
        if not isinstance(data, bytes):
            data = bytes(data) if isinstance(data, (bytearray, memoryview)) else data
        hit = self._memo.get(data) if isinstance(data, bytes) else None
        if hit is None:
            try:
                d = decode_delta(data, self.nx, self.ny, max_bytes=self.max_bytes)
                if d._grid is None:
                    d.indices.setflags(write=False)
                    d.stamps.setflags(write=False)
                    newest = int(d.stamps.max()) if len(d) else 0
                else:  # the dense form: read-only already, its cells found only if asked for
                    newest = int(d._grid.max())
                hit = (d, newest)
            except DeltaDecodeError as exc:
                hit = (str(exc), exc.reason)
            if isinstance(data, bytes):
                if len(self._memo) >= self.capacity:
                    self._memo.clear()
                self._memo[data] = hit
        if isinstance(hit[0], str):  # a fresh error each time (a raised one would grow its traceback)
            raise DeltaDecodeError(hit[0], hit[1])
        return hit
