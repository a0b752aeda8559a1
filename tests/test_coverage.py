import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from antiflock_agents.coverage import (
    FORMAT_AGE_RUNS,
    FORMAT_AGES,
    FORMAT_RUNS,
    CoverageMap,
    Delta,
    DeltaDecoder,
    decode_delta,
    encode_delta,
)
from antiflock_agents.errors import DeltaDecodeError
from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params

NX, NY = 12, 9


def maps(nx=NX, ny=NY):
    return st.lists(st.integers(0, 50), min_size=nx * ny, max_size=nx * ny).map(
        lambda v: _map_of(np.array(v, dtype=np.uint32), nx, ny))


def _map_of(stamps, nx=NX, ny=NY):
    m = CoverageMap(nx, ny)
    m.merge(Delta.from_cells(np.arange(stamps.size), stamps))
    return m


def deltas(nx=NX, ny=NY):
    return st.dictionaries(st.integers(0, nx * ny - 1), st.integers(1, 2**32 - 1), max_size=nx * ny).map(
        lambda d: Delta.from_cells(list(d.keys()), list(d.values())))


def merged(*ms):
    out = CoverageMap(NX, NY)
    for m in ms:
        out.merge_map(m)
    return out


@given(maps(), maps())
def test_merge_commutative(a, b):
    assert merged(a, b) == merged(b, a)


@given(maps(), maps(), maps())
def test_merge_associative(a, b, c):
    ab = merged(a, b)
    bc = merged(b, c)
    assert merged(ab, c) == merged(a, bc)


@given(maps())
def test_merge_idempotent(a):
    m = a.copy()
    assert m.merge_map(a) == 0
    assert m == a


@given(maps(), maps())
def test_merge_is_elementwise_max(a, b):
    assert np.array_equal(merged(a, b).stamps, np.maximum(a.stamps, b.stamps))


@given(deltas())
def test_codec_roundtrip(d):
    assert decode_delta(encode_delta(d, NX, NY), NX, NY) == d


@given(st.lists(st.tuples(st.floats(0, 2000), st.floats(0, 2000)), min_size=1, max_size=40))
def test_codec_roundtrip_on_sensor_disks(points):
    p = Params()
    g = Grid.from_params(p)
    m = CoverageMap(g.nx, g.ny)
    for k, (x, y) in enumerate(points):
        m.mark(g.disk_indices(x, y, p.Rs), k + 1)
    d = m.full()
    assert decode_delta(encode_delta(d, g.nx, g.ny), g.nx, g.ny) == d


@given(st.lists(st.tuples(st.integers(0, NX * NY - 1), st.integers(1, 30), st.booleans()), max_size=60))
def test_replaying_deltas_equals_merging_full_maps(ops):
    """A map that ships a delta after each change; a receiver that merges the encoded
    deltas (in reverse order, to show order does not matter) ends equal to one that merged
    the sender's full map."""
    sender = CoverageMap(NX, NY)
    sent = 0
    wire = []
    for cell, stamp, ship in ops:
        sender.mark(np.array([cell]), stamp)
        if ship:
            wire.append(encode_delta(sender.delta_since(sent), NX, NY))
            sent = sender.version
    wire.append(encode_delta(sender.delta_since(sent), NX, NY))
    rx = CoverageMap(NX, NY)
    for blob in reversed(wire):
        rx.merge(decode_delta(blob, NX, NY))
    assert rx == merged(sender)


def test_delta_since_is_exactly_the_raised_cells():
    m = CoverageMap(NX, NY)
    m.mark(np.array([1, 2, 3]), 5)
    v = m.version
    m.mark(np.array([3, 4]), 7)
    m.mark(np.array([1]), 2)  # lower stamp: no change
    d = m.delta_since(v)
    assert d.indices.tolist() == [3, 4] and d.stamps.tolist() == [7, 7]


def test_disk_delta_is_small():
    p = Params()
    g = Grid.from_params(p)
    m = CoverageMap(g.nx, g.ny)
    m.mark(g.disk_indices(1000, 1000, p.Rs), 10)
    blob = encode_delta(m.full(), g.nx, g.ny)
    assert blob[0] == FORMAT_RUNS
    assert len(blob) < 80  # 112 cells under one disk, one stamp
    assert len(blob) < 0.01 * 4 * g.size


def test_fragmented_map_uses_dense_form_and_roundtrips():
    p = Params()
    g = Grid.from_params(p)
    rng = np.random.default_rng(3)
    m = CoverageMap(g.nx, g.ny)
    m.merge(Delta.from_cells(np.arange(g.size), rng.integers(1, 5000, g.size)))
    blob = encode_delta(m.full(), g.nx, g.ny)
    assert blob[0] == FORMAT_AGES
    assert decode_delta(blob, g.nx, g.ny) == m.full()


@pytest.mark.parametrize("oldest", [1, 255, 256, 65535, 65536, 2**32 - 2])
@pytest.mark.parametrize("fragmented", [True, False])
def test_dense_forms_roundtrip_at_every_width(oldest, fragmented):
    """Ages in one, two or four bytes: the form takes the fewest that hold the oldest. Ages
    of a few stamps over whole rows go as runs of equal ages; a fragmented delta (every
    other cell, a stamp each), whose runs would take more bytes than its ages, one by one."""
    import msgpack
    rng = np.random.default_rng(oldest)
    top = 2**32 - 1 if oldest > 65536 else oldest + 7
    if fragmented:
        cells = np.arange(0, NX * NY, 2)
        stamps = rng.integers(top + 1 - oldest, top + 1, cells.size, endpoint=False).astype(np.uint32)
    else:
        cells = np.arange(NX * NY // 3, NX * NY)
        stamps = np.where(cells < NX * NY // 2, top, top + 1 - oldest).astype(np.uint32)
    stamps[0], stamps[-1] = top, top + 1 - oldest
    d = Delta.from_cells(cells, stamps)
    blob = encode_delta(d, NX, NY)
    assert blob[0] == (FORMAT_AGES if fragmented else FORMAT_AGE_RUNS)
    assert msgpack.unpackb(blob[1:])[3] == (1 if oldest < 256 else 2 if oldest < 65536 else 4)
    assert decode_delta(blob, NX, NY) == d


def test_a_run_longer_than_a_run_length_holds_is_sent_as_several():
    nx = ny = 300  # 90 000 cells of one age: more than a one-byte run length holds
    d = Delta.from_cells(np.arange(nx * ny), np.full(nx * ny, 4, np.uint32))
    blob = encode_delta(d, nx, ny)
    assert blob[0] == FORMAT_AGE_RUNS and len(blob) < 64
    assert decode_delta(blob, nx, ny) == d


def test_age_runs_that_do_not_cover_the_grid_once_or_lie_about_their_count_are_refused():
    import zlib

    import msgpack

    def blob(values, lengths, nruns=None, top=9, width=1, raw=None):
        v = np.array(values, np.uint8).tobytes()
        n = np.array(lengths, np.uint8).tobytes()
        z = zlib.compress(v + n) if raw is None else raw
        count = len(values) if nruns is None else nruns
        return bytes([FORMAT_AGE_RUNS]) + msgpack.packb([NY, NX, top, width, count, z])

    size = NX * NY
    assert size == 108
    assert decode_delta(blob([0, 3, 0], [5, 1, size - 6]), NX, NY) == Delta(np.array([5]), np.array([7], np.uint32))
    assert len(decode_delta(blob([0], [size]), NX, NY)) == 0
    for b, match in ((blob([0, 3], [5, size - 6]), "cover the grid once"),
                     (blob([0, 3], [5, size - 4]), "cover the grid once"),
                     (blob([0, 3, 0], [5, 0, size - 5]), "cover the grid once"),
                     (blob([0, 10], [5, size - 5]), "older than the first tick"),
                     (blob([0, 3], [5, size - 5], nruns=3), "wrong size"),
                     (blob([0, 3], [5, size - 5], nruns=0), "run count"),
                     (blob([0, 3], [5, size - 5], nruns=size + 1), "run count"),
                     (blob([0, 3], [5, size - 5], nruns=2.0), "run count"),
                     (blob([0, 3], [5, size - 5], nruns=True), "run count"),
                     (blob([0, 3], [5, size - 5], top=0), "top stamp"),
                     (blob([0, 3], [5, size - 5], width=3), "width"),
                     (blob([0, 3], [5, size - 5], raw=b"junk"), "decompressing"),
                     (blob([0, 3], [5, size - 5], raw=zlib.compress(bytes(10**6))), "wrong size"),
                     (bytes([FORMAT_AGE_RUNS]) + msgpack.packb([NY, NX, 9, 1, b""]), "expected")):
        with pytest.raises(DeltaDecodeError, match=match):
            decode_delta(b, NX, NY)


def test_dense_form_rejects_ages_beyond_its_top_and_bad_headers():
    import zlib

    import msgpack
    ages = np.zeros(NX * NY, np.uint8)
    ages[3] = 9
    raw = zlib.compress(ages.tobytes())
    for body, match in (([NY, NX, 8, 1, raw], "older than the first tick"),
                        ([NY, NX, 0, 1, raw], "top stamp"), ([NY, NX, 2**32, 1, raw], "top stamp"),
                        ([NY, NX, 9.0, 1, raw], "top stamp"), ([NY, NX, 9, 3, raw], "width"),
                        ([NY, NX, 9, 2, raw], "wrong size"), ([NY, NX, 9, 1, b"junk"], "decompressing"),
                        ([NY, NX, 9, 1], "expected")):
        with pytest.raises(DeltaDecodeError, match=match):
            decode_delta(bytes([FORMAT_AGES]) + msgpack.packb(body), NX, NY)
    assert decode_delta(bytes([FORMAT_AGES]) + msgpack.packb([NY, NX, 9, 1, raw]), NX, NY) == \
        Delta(np.array([3]), np.array([1], np.uint32))
    nothing = zlib.compress(bytes(NX * NY))  # every age 0: no cell
    assert len(decode_delta(bytes([FORMAT_AGES]) + msgpack.packb([NY, NX, 9, 1, nothing]), NX, NY)) == 0
    assert len(decode_delta(bytes([FORMAT_AGES]) + msgpack.packb([NY, 0, 9, 1, zlib.compress(b"")]), 0, NY)) == 0


@pytest.mark.parametrize("blob", [
    b"",
    b"\x07" + b"\x90",
    b"\x01\xc1",  # msgpack never-used byte
    b"\x01" + bytes([0x93, 9, 12, 0x90]),  # wrong arity
    b"\x01" + bytes([0x95, 8, 12, 0x90, 0x90, 0x90]),  # wrong grid
])
def test_decode_rejects_garbage(blob):
    with pytest.raises(DeltaDecodeError):
        decode_delta(blob, NX, NY)


def test_decode_rejects_out_of_grid_runs_and_duplicates():
    import msgpack
    leaves_row = b"\x01" + msgpack.packb([NY, NX, [5], [1], [0, 10, 5]])
    with pytest.raises(DeltaDecodeError, match="leaves its row"):
        decode_delta(leaves_row, NX, NY)
    below = b"\x01" + msgpack.packb([NY, NX, [5], [1], [NY, 0, 1]])
    with pytest.raises(DeltaDecodeError, match="below the grid"):
        decode_delta(below, NX, NY)
    twice = b"\x01" + msgpack.packb([NY, NX, [5, 6], [1, 1], [0, 0, 2, 0, 1, 2]])
    with pytest.raises(DeltaDecodeError, match="twice"):
        decode_delta(twice, NX, NY)
    zero = b"\x01" + msgpack.packb([NY, NX, [0], [1], [0, 0, 1]])
    with pytest.raises(DeltaDecodeError, match="stamps"):
        decode_delta(zero, NX, NY)


def test_digest_tracks_content():
    a, b = CoverageMap(NX, NY), CoverageMap(NX, NY)
    assert a.digest() == b.digest()
    a.mark(np.array([5]), 3)
    assert a.digest() != b.digest()
    b.merge_map(a)
    assert a.digest() == b.digest()


@pytest.mark.parametrize("runs", [[0, 1.5, 1], [0, True, 1], [0, "a", 1], [[0], 1, 1], [0, 2**64 - 1, 1]])
def test_decode_rejects_non_integer_fields(runs):
    import msgpack
    blob = b"\x01" + msgpack.packb([NY, NX, [5], [1], runs])
    with pytest.raises(DeltaDecodeError, match="runs"):
        decode_delta(blob, NX, NY)


@given(st.lists(deltas(), max_size=6), maps())
def test_merge_many_is_merging_one_by_one(ds, start):
    """Small deltas go cell by cell, large ones (over 1/16 of the grid) as a dense max:
    either way the map, and the cells its next delta holds, equal one-by-one merges."""
    a, b = start.copy(), start.copy()
    va, vb = a.version, b.version
    raised = sum(a.merge(d) for d in ds)
    assert b.merge_many(list(ds)) == len(np.flatnonzero(a.stamps != start.stamps)) <= raised
    assert a == b
    assert a.delta_since(va) == b.delta_since(vb)


@given(st.lists(deltas(), max_size=4), maps())
def test_deltas_off_the_wire_merge_as_the_deltas_sent(ds, start):
    """A dense delta is decoded to the stamps grid it is merged as, its cells found only
    when asked for: merged alone or together, it gives the map (and versions) the delta
    that was sent gives, and its cells are that delta's, read-only."""
    wire = [decode_delta(encode_delta(d, NX, NY), NX, NY) for d in ds]
    a, b, c = start.copy(), start.copy(), start.copy()
    va, vb = a.version, b.version
    assert a.merge_many(list(ds)) == b.merge_many(wire)
    for d in wire:
        c.merge(d)
    assert a == b == c
    assert a.delta_since(va) == b.delta_since(vb)
    for sent, got in zip(ds, wire, strict=True):
        assert len(got) == len(sent) and got == sent
        if len(sent) and encode_delta(sent, NX, NY)[0] in (FORMAT_AGES, FORMAT_AGE_RUNS):
            assert not got.indices.flags.writeable and not got.stamps.flags.writeable


def test_a_shared_decoder_decodes_each_message_once_and_hands_out_read_only_arrays():
    m = CoverageMap(NX, NY)
    m.mark(np.arange(20), 7)
    blob = encode_delta(m.full(), NX, NY)
    dec = DeltaDecoder(NX, NY, capacity=2)
    d1, newest = dec.decode(blob)
    d2, _ = dec.decode(bytes(blob))  # equal bytes, another object
    assert d1 is d2 and newest == 7 and d1 == m.full()
    with pytest.raises(ValueError):
        d1.stamps[0] = 1  # shared by every receiver: nobody may change it
    for junk in (b"\x01\xc1", b"\x01\xc1"):  # a malformed one is remembered, and raises each time
        with pytest.raises(DeltaDecodeError, match="not msgpack") as err:
            dec.decode(junk)
        assert err.value.reason == "not msgpack"
    other = encode_delta(Delta(np.array([3]), np.array([9], np.uint32)), NX, NY)
    dec.decode(other)  # past its capacity it forgets, and decodes again
    assert len(dec._memo) <= 2
    d3, _ = dec.decode(blob)
    assert d3 == d1
