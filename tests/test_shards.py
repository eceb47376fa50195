"""`RowReader` reads exactly what zarr reads, on every layout phrvla writes, and falls back to zarr otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from phrvla.errors import PhrvlaError
from phrvla.shards import RowReader

ROWS, P, D = 37, 3, 5  # 37 rows: the last shard and the last chunk are partial


def _array(path, *, compressors, shards=(16, P, D), chunks=(4, P, D), filled=slice(0, ROWS)):
    a = zarr.create_array(
        path, shape=(ROWS, P, D), dtype="float16", chunks=chunks, shards=shards, compressors=compressors,
        fill_value=np.nan,
    )  # fmt: skip
    data = np.random.default_rng(0).normal(size=(ROWS, P, D)).astype(np.float16)
    a[filled] = data[filled]
    return a


WINDOWS = [(0, 1), (0, ROWS), (3, 9), (14, 19), (15, 17), (30, ROWS), (36, ROWS), (5, 5)]
LAYOUTS = {
    "lz4 sharded": dict(compressors=BloscCodec(cname="lz4", clevel=5, shuffle="shuffle", typesize=2)),
    "zstd sharded": dict(compressors=BloscCodec(cname="zstd", clevel=3, shuffle="shuffle", typesize=2)),
    "uncompressed sharded": dict(compressors=None),
    "lz4 unsharded": dict(compressors=BloscCodec(cname="lz4"), shards=None, chunks=(8, P, D)),
    "partly written": dict(compressors=BloscCodec(cname="lz4"), filled=slice(18, 27)),  # shards 0 and 2 missing
}


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_direct_reads_equal_zarr(tmp_path, layout):
    a = _array(tmp_path / "a.zarr", **LAYOUTS[layout])
    reader = RowReader(tmp_path / "a.zarr")
    assert reader.direct is not None  # a layout phrvla writes is read directly, not through zarr
    for lo, hi in WINDOWS:
        got = reader.read(lo, hi)
        assert got.dtype == np.float16 and got.shape == (hi - lo, P, D)
        np.testing.assert_array_equal(got, a[lo:hi])  # NaN (unwritten) rows included


# strided horizons: rows within one chunk, across chunks and shards, the partial last chunk, unwritten rows
ROW_SETS = [[0], [3, 5, 7, 9, 11], [14, 17, 20, 23], [1, 2, 3], [12, 22, 32, 36], [35, 36]]


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_reads_of_given_rows_equal_zarr(tmp_path, layout):
    a = _array(tmp_path / "a.zarr", **LAYOUTS[layout])
    reader = RowReader(tmp_path / "a.zarr")
    for rows in ROW_SETS:
        got = reader.read_rows(np.array(rows))
        assert got.dtype == np.float16 and got.shape == (len(rows), P, D)
        np.testing.assert_array_equal(got, a[:][rows])  # NaN (unwritten) rows included


def test_other_codecs_fall_back_to_zarr(tmp_path):
    a = _array(tmp_path / "z.zarr", compressors=ZstdCodec(level=1))  # not a Blosc chain phrvla writes
    reader = RowReader(tmp_path / "z.zarr")
    assert reader.direct is None
    np.testing.assert_array_equal(reader.read(3, 20), a[3:20])
    np.testing.assert_array_equal(reader.read_rows(np.array([3, 9, 20])), a[:][[3, 9, 20]])


def test_a_pickled_reader_reopens_its_maps(tmp_path):
    import pickle

    a = _array(tmp_path / "a.zarr", **LAYOUTS["lz4 sharded"])
    reader = RowReader(tmp_path / "a.zarr")
    reader.read(0, 5)  # maps a shard in this process
    clone = pickle.loads(pickle.dumps(reader))  # what a DataLoader worker gets
    assert clone._shards == {}
    np.testing.assert_array_equal(clone.read(10, 20), a[10:20])


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_reads_into_a_given_array_equal_zarr(tmp_path, layout):
    a = _array(tmp_path / "a.zarr", **LAYOUTS[layout])
    reader = RowReader(tmp_path / "a.zarr")
    for lo, hi in WINDOWS:
        want = a[lo:hi]
        into = np.full((hi - lo, P, D), 7, dtype=np.float16)  # contiguous: whole chunks decode straight in
        assert reader.read(lo, hi, out=into) is into
        np.testing.assert_array_equal(into, want)
        wide = np.full((hi - lo, 2 * P, D), 7, dtype=np.float16)  # a strided view (multicam token blocks)
        reader.read(lo, hi, out=wide[:, P:])
        np.testing.assert_array_equal(wide[:, P:], want)
        assert (wide[:, :P] == 7).all()  # nothing written outside the view
        as32 = reader.read(lo, hi, out=np.zeros((hi - lo, P, D), dtype=np.float32))
        np.testing.assert_array_equal(as32, want.astype(np.float32))


def _damaged_copy(tmp_path, siglip_store, edit):
    from conftest import copy_tree

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    edit(store / "observation.images.wrist" / "patch" / "c" / "1" / "0" / "0")  # rows 8..15: episode 1
    return store


@pytest.mark.parametrize(
    ("edit", "what"),
    [
        (lambda f: f.unlink(), "file c/1/0/0 is missing, though it holds rows of complete episodes"),
        (lambda f: f.write_bytes(f.read_bytes()[:10]), "file c/1/0/0 is truncated (10 bytes)"),
    ],
)
def test_a_missing_or_truncated_shard_of_complete_episodes_is_refused(tmp_path, siglip_store, edit, what):
    from phrvla.errors import PhrvlaError
    from phrvla.targets import TargetReader, TargetSpec

    store = _damaged_copy(tmp_path, siglip_store, edit)
    with pytest.raises(PhrvlaError) as e:  # not NaN targets (or a ValueError from inside numpy)
        TargetReader(store, TargetSpec(cameras=("observation.images.wrist",), target_type="absolute"))
    assert str(e.value) == (
        f"target store {store} is damaged: observation.images.wrist/patch {what}; delete the whole store "
        f"(rm -r {store}) and run phrvla-precompute again, or restore it from a copy"
    )


def _flip_index_byte(f):
    b = bytearray(f.read_bytes())
    b[-4 - 16 * 2] ^= 0x01  # the first chunk's offset (2 chunks of 4 rows per 8-row shard), the data untouched
    f.write_bytes(bytes(b))


def test_a_shard_whose_index_fails_its_checksum_is_refused_as_zarr_refuses_it(tmp_path, siglip_store):
    store = _damaged_copy(tmp_path, siglip_store, _flip_index_byte)
    arr = store / "observation.images.wrist" / "patch"
    with pytest.raises(Exception, match="crc32c|checksum"):
        zarr.open_array(arr, mode="r")[8:16]  # zarr itself refuses it
    reader = RowReader(arr)
    with pytest.raises(PhrvlaError) as e:  # was: rows decoded from one byte further into the shard, or garbage
        reader.read(8, 12)
    assert "observation.images.wrist/patch file c/1/0/0 has a corrupt shard index (its crc32c does not match)" in str(
        e.value
    )
    np.testing.assert_array_equal(reader.read(0, 8), zarr.open_array(arr, mode="r")[0:8])  # other shards read on


def test_rows_of_incomplete_episodes_still_read_as_fill(tmp_path, siglip_store):
    from phrvla.store import TargetStore

    store = _damaged_copy(tmp_path, siglip_store, lambda f: f.unlink())
    g = zarr.open_group(store, mode="r+")
    g["meta"]["complete"][:] = [True, False, True]  # the shard's rows 8..15 are all episode 1's
    reader = RowReader(store / "observation.images.wrist" / "patch")
    assert np.isnan(reader.read(8, 16)).all()
    np.testing.assert_array_equal(
        reader.read(0, 8), TargetStore.open(store).array("observation.images.wrist", "patch")[:8]
    )
