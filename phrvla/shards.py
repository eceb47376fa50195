"""Fast reads of row windows from a store's sharded arrays, straight from the shard files.

zarr-python 3.1 reads a chunk through its asyncio event loop and a thread hop per file access, about
0.6 ms per chunk whatever its size: a trainer's random 5-frame windows of SigLIP-base patch latents
then arrive at ~250 windows/s per core, whatever the codec. `RowReader` reads the same bytes itself:
it memory-maps each shard file once, reads the shard index (Zarr v3 `sharding_indexed`, index at
the end, little-endian uint64 (offset, nbytes) pairs and a crc32c, checked as zarr checks it) and
decompresses the chunks it needs with numcodecs' Blosc, the codec zarr itself uses. That is 5-10x faster
(docs/performance.md). It handles exactly the codec chain phrvla writes (bytes, optional Blosc);
anything else is read through zarr. Tests check it against zarr on every layout.

In a phrvla store, rows of complete episodes must be on disk: a shard file or chunk missing for
them, or a truncated or corrupt one, is a `DamagedStoreError`, never NaN fill. Only rows of
episodes not complete yet (when the reader was made) read as the fill value where unwritten.
"""

from __future__ import annotations

import json
import mmap
from pathlib import Path

import google_crc32c
import numpy as np
from numcodecs import Blosc

from phrvla.store import TargetStore, damaged, is_store

EMPTY = 2**64 - 1  # offset and nbytes of a chunk that was never written


class RowReader:
    """Rows `[a, b)` of one sharded array of a store, as numpy.

    Args:
        array_dir: the array's directory (holding its `zarr.json`), e.g. `STORE.zarr/<camera>/delta_patch`.
    """

    def __init__(self, array_dir: str | Path, required: np.ndarray | None | str = "store"):
        """`required`: (N,) bool, the rows that must be on disk (complete episodes'); "store": read from the
        array's phrvla store (None outside one); None: none (every unwritten row reads as the fill value)."""
        self.dir = Path(array_dir)
        self.store_path = self.dir.parent.parent
        try:
            meta = json.loads((self.dir / "zarr.json").read_text())
        except (OSError, ValueError) as e:
            raise damaged(self.store_path, f"{self._name}/zarr.json cannot be read", e) from e
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        self.fill = np.nan if meta["fill_value"] == "NaN" else meta["fill_value"]
        self.shard_shape = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        self._zarr = None
        self.direct = _direct_layout(meta, len(self.shape))
        if self.direct is not None:
            self.chunk_shape, self.compressed, self.sharded = self.direct
            self.chunks_per_shard = self.shard_shape[0] // self.chunk_shape[0]
        self._shards: dict[int, tuple[mmap.mmap, np.ndarray | None] | None] = {}
        if isinstance(required, str):
            required = TargetStore.open(self.store_path).filled_rows() if is_store(self.store_path) else None
        self.required = required
        if self.direct is not None and self.required is not None:  # missing or truncated shards fail here, early
            for k in np.unique(np.flatnonzero(self.required) // self.shard_shape[0]):
                self._check_size(k, self._file(k))

    @property
    def _name(self) -> str:
        return f"{self.dir.parent.name}/{self.dir.name}"

    def _file(self, k: int) -> Path:
        return self.dir / "/".join(["c", str(k)] + ["0"] * (len(self.shape) - 1))

    def _needed(self, a: int, b: int) -> bool:
        """True when rows a..b-1 hold rows of complete episodes."""
        return self.required is not None and bool(self.required[a:b].any())

    def _damaged(self, path: Path, what: str, error: BaseException | None = None) -> Exception:
        rel = path.relative_to(self.dir)
        return damaged(self.store_path, f"{self._name} file {rel} {what}", error)

    @property
    def _index_bytes(self) -> int:
        """Bytes of a shard file's index: (offset, nbytes) uint64 pairs and a crc32c."""
        return 16 * self.chunks_per_shard + 4 if self.sharded else 0

    def _check_size(self, k: int, path: Path) -> None:
        """Refuses shard file k when it is missing though it holds rows of complete episodes, or is truncated."""
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            if not self._needed(k * self.shard_shape[0], (k + 1) * self.shard_shape[0]):
                return
            raise self._damaged(path, "is missing, though it holds rows of complete episodes") from None
        if size < max(self._index_bytes, 1):
            raise self._damaged(path, f"is truncated ({size} bytes)")

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_shards": {}, "_zarr": None}  # maps are reopened per process

    def read(self, a: int, b: int, out: np.ndarray | None = None) -> np.ndarray:
        """Rows a..b-1: (b - a, *row_shape) in the store's dtype; unwritten rows are the fill value.

        `out`: an array of that shape (any dtype) to read into, saving a copy.
        """
        if out is None:
            out = np.empty((b - a, *self.shape[1:]), dtype=self.dtype)
        if self.direct is None:
            out[...] = self._read_zarr(a, b)
            return out
        rows = self.chunk_shape[0]
        for c in range(a // rows, -(-b // rows)):  # every chunk the window touches
            lo, hi = max(a, c * rows), min(b, (c + 1) * rows)
            dest = out[lo - a : hi - a]
            whole = lo == c * rows and hi - lo == rows  # (a partial edge chunk is stored full size)
            if whole and dest.dtype == self.dtype and dest.flags.c_contiguous and self._decode_into(c, dest):
                continue
            dest[...] = self._chunk(c)[lo - c * rows : hi - c * rows]
        return out

    def read_rows(self, rows: np.ndarray) -> np.ndarray:
        """Rows `rows` (strictly ascending, e.g. t, t+S, t+2S): (len(rows), *row_shape) in the store's dtype, each
        chunk they touch decoded once. Chunks between them are not read (a strided horizon reads its own rows);
        where the rows touch every chunk of their window anyway, the window is read whole, straight into its
        buffer, and sliced."""
        rows = np.asarray(rows)
        lo, hi = int(rows[0]), int(rows[-1]) + 1
        n = self.chunk_shape[0] if self.direct is not None else 1
        if self.direct is None or len(np.unique(rows // n)) == (hi - 1) // n - lo // n + 1:
            window = self.read(lo, hi)
            step = np.diff(rows)
            return window[:: int(step[0])] if len(step) and (step == step[0]).all() else window[rows - lo]
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        chunk = None
        scratch = np.empty(self.chunk_shape, dtype=self.dtype)  # one decoded chunk at a time
        for i, r in enumerate(int(r) for r in rows):
            if r // n != chunk:
                chunk = r // n
                whole = (chunk + 1) * n <= self.shape[0]  # (a partial last chunk is stored full size too)
                data = scratch if whole and self._decode_into(chunk, scratch) else self._chunk(chunk)
            out[i] = data[r - chunk * n]
        return out

    def _decode_into(self, c: int, dest: np.ndarray) -> bool:
        """Decompresses chunk c straight into `dest` (one whole chunk, contiguous); False if it is unwritten."""
        raw = self._raw(c)
        if raw is None:
            return False
        if self.compressed:
            self._decode(c, raw, dest)
        else:
            dest.reshape(-1).view(np.uint8)[:] = np.frombuffer(raw, dtype=np.uint8)
        return True

    def _raw(self, c: int) -> memoryview | None:
        """Chunk c's stored bytes, a view of the mapped shard (no copy); None when it was never written."""
        shard, j = divmod(c, self.chunks_per_shard)
        mapped = self._shard(shard)
        if mapped is None:
            return None
        buf, index = mapped
        offset, nbytes = (int(v) for v in index[j]) if index is not None else (0, len(buf))
        if offset == EMPTY:
            if self._needed(c * self.chunk_shape[0], (c + 1) * self.chunk_shape[0]):
                raise self._damaged(self._file(shard), f"lacks chunk {c}, which holds rows of complete episodes")
            return None
        if offset + nbytes > len(buf) - self._index_bytes:
            raise self._damaged(self._file(shard), f"is truncated (chunk {c} lies past its end)")
        return memoryview(buf)[offset : offset + nbytes]

    def _chunk(self, c: int) -> np.ndarray:
        n_rows = min(self.chunk_shape[0], self.shape[0] - c * self.chunk_shape[0])
        raw = self._raw(c)
        if raw is None:
            return np.full((n_rows, *self.shape[1:]), self.fill, dtype=self.dtype)
        data = self._decode(c, raw) if self.compressed else raw
        return np.frombuffer(data, dtype=self.dtype).reshape(self.chunk_shape)[:n_rows]

    def _decode(self, c: int, raw: memoryview, out: np.ndarray | None = None):
        try:
            return Blosc().decode(raw, out=out)
        except Exception as e:  # a corrupt chunk
            raise self._damaged(self._file(c // self.chunks_per_shard), f"has a corrupt chunk {c}", e) from e

    def _shard(self, k: int) -> tuple[mmap.mmap, np.ndarray] | None:
        if k not in self._shards:
            path = self._file(k)
            self._check_size(k, path)
            try:
                with open(path, "rb") as f:
                    buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except FileNotFoundError:
                self._shards[k] = None  # never written (rows of incomplete episodes only): fill value
                return None
            n = self.chunks_per_shard
            index = None  # an unsharded array: the file is one chunk
            if self.sharded:
                at = len(buf) - 4 - 16 * n
                if google_crc32c.value(buf[at:-4]) != int.from_bytes(buf[-4:], "little"):  # as zarr checks it
                    raise self._damaged(path, "has a corrupt shard index (its crc32c does not match)")
                index = np.frombuffer(buf, dtype="<u8", count=2 * n, offset=at).reshape(n, 2)
            self._shards[k] = (buf, index)
        return self._shards[k]

    def _read_zarr(self, a: int, b: int) -> np.ndarray:
        import zarr

        if self._zarr is None:
            self._zarr = zarr.open_array(self.dir, mode="r")
        return self._zarr[a:b]


def _direct_layout(meta: dict, ndim: int) -> tuple[tuple[int, ...], bool, bool] | None:
    """(chunk_shape, compressed, sharded) when the array uses a codec chain phrvla writes, else None.

    Those are: `sharding_indexed` (index at the end, bytes + crc32c) around bytes (little-endian)
    and optionally Blosc, or the same bytes (+ Blosc) chain unsharded, whole rows per chunk.
    """
    codecs = meta.get("codecs", [])
    if meta.get("storage_transformers") or meta["chunk_key_encoding"] != {
        "name": "default",
        "configuration": {"separator": "/"},
    }:
        return None
    grid = meta["chunk_grid"]["configuration"]["chunk_shape"]
    sharded = len(codecs) == 1 and codecs[0]["name"] == "sharding_indexed"
    chunk = grid
    if sharded:
        cfg = codecs[0]["configuration"]
        codecs, chunk = cfg["codecs"], cfg["chunk_shape"]
        if cfg.get("index_location", "end") != "end" or [c["name"] for c in cfg["index_codecs"]] != ["bytes", "crc32c"]:
            return None
    names = [c["name"] for c in codecs]
    if (
        not names
        or names[0] != "bytes"
        or names[1:] not in ([], ["blosc"])
        or codecs[0].get("configuration", {}).get("endian", "little") != "little"
        or len(chunk) != ndim
        or any(s % c for s, c in zip(grid, chunk, strict=True))
        or list(chunk[1:]) != list(meta["shape"][1:])  # whole rows per chunk
    ):
        return None
    return tuple(chunk), names[1:] == ["blosc"], sharded
