"""The target store: frozen-encoder latents of every dataset frame in a Zarr v3 hierarchy.

The format is specified in docs/store-format.md. In short, row i of every per-frame array is
LeRobot global frame `index` i:

    STORE.zarr/                      root attributes: format, version, dataset, encoder, ...
      meta/episode_index   [E] int64
      meta/first_index     [E] int64   first global row of the episode
      meta/last_index      [E] int64   last global row of the episode (inclusive)
      meta/complete        [E] bool    all cameras' rows of the episode are durable
      meta/delta_valid     [N] bool    False on the last frame of every episode
      <camera key>/patch        [N, P, D]   s_t, patch tokens
      <camera key>/mean         [N, D]      s_t averaged over P (float32 before storing)
      <camera key>/delta_patch  [N, P, D]   s_{t+1} - s_t inside an episode, 0 at its last frame
      <camera key>/delta_mean   [N, D]

Rows of episodes not computed yet are unwritten and read as NaN (the fill value).
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.storage import LocalStore

from phrvla.dataset import Episode
from phrvla.errors import PhrvlaError, first_line
from phrvla.faults import crash_point
from phrvla.leases import check_no_live_tasks
from phrvla.locks import beside, exclusive, held, held_shared, shared

FORMAT = "phrvla-targets"
FORMAT_VERSION = 3  # 3: meta/frames_digest; 2: Blosc cname recorded in `layout`, lz4 by default (1: zstd only)
FRAMES_DIGEST = "frames_digest"  # meta array (E,) uint64: the frames a complete episode was computed from (v3)
PATCH_ARRAYS = ("patch", "delta_patch")
MEAN_ARRAYS = ("mean", "delta_mean")
ARRAYS = PATCH_ARRAYS + MEAN_ARRAYS
META_EPISODE_ARRAYS = ("episode_index", "first_index", "last_index", "complete")
DTYPES = ("float16", "float32")  # storage dtypes of the latents
# the keys of the root attributes' tables that every store records (format 1 on); a table's other keys are
# optional: encoder.config_sha256 (since format 3), layout.cname (since format 2; zstd before)
ROOT_TABLES = {
    "dataset": ("repo_id", "root", "codebase_version", "fps", "total_frames", "total_episodes", "fingerprint"),
    "encoder": ("name", "checkpoint", "source", "resolved_path", "revision", "weights_sha256", "random_init",
                "model_class", "preprocessing", "num_parameters", "image_size", "patch_size", "patch_grid", "dim",
                "frame_latent", "num_patches"),
    "layout": ("chunk_rows", "shard_rows", "clevel", "dtype"),
}  # fmt: skip


@dataclass(frozen=True)
class StoreLayout:
    """Chunking, sharding, compression and dtype of the per-frame arrays.

    Defaults were chosen by `python -m phrvla.bench layout` (see docs/performance.md).
    """

    chunk_rows: int | None = None  # frames per chunk of the patch arrays; None: `auto_chunk_rows`
    shard_rows: int = 256  # frames per shard file; every per-frame array shards rows identically
    cname: str = "lz4"  # Blosc compressor: "lz4" (fast random reads, the default) or "zstd" (smaller)
    clevel: int | None = None  # Blosc level; None: 5 for lz4, 3 for zstd
    dtype: str = "float16"  # storage dtype of the latents ("float16" or "float32")

    def __post_init__(self):
        for flag, value in (("--chunk-rows", self.chunk_rows), ("--shard-rows", self.shard_rows)):
            if value is not None and value <= 0:
                raise PhrvlaError(f"{flag} must be positive, got {value}")
        if self.chunk_rows is not None and self.shard_rows % self.chunk_rows:
            raise PhrvlaError(
                f"--shard-rows ({self.shard_rows}) must be a multiple of --chunk-rows ({self.chunk_rows})"
            )
        if self.dtype not in DTYPES:
            raise PhrvlaError(f"--dtype (the storage dtype) must be float16 or float32, got '{self.dtype}'")
        if self.cname not in CNAMES:
            raise PhrvlaError(f"--compressor must be one of {', '.join(CNAMES)}, got '{self.cname}'")
        if self.clevel is not None and not 0 <= self.clevel <= 9:
            raise PhrvlaError(f"clevel must be in 0..9, got {self.clevel}")

    def resolved(self, *, num_frames: int, row_bytes: int) -> StoreLayout:
        """The concrete layout for an array of `num_frames` rows of `row_bytes` bytes each."""
        chunk = self.chunk_rows or auto_chunk_rows(row_bytes, self.shard_rows)
        shard = min(self.shard_rows, _round_up(num_frames, chunk))  # a small dataset gets one shard
        return replace(
            self,
            chunk_rows=chunk,
            shard_rows=shard,
            clevel=DEFAULT_CLEVEL[self.cname] if self.clevel is None else self.clevel,
        )

    def compressor(self) -> BloscCodec:
        clevel = DEFAULT_CLEVEL[self.cname] if self.clevel is None else self.clevel
        return BloscCodec(cname=self.cname, clevel=clevel, shuffle="shuffle", typesize=np.dtype(self.dtype).itemsize)


CNAMES = ("lz4", "zstd")
DEFAULT_CLEVEL = {"lz4": 5, "zstd": 3}
CHUNK_TARGET_BYTES = 512 * 1024


def auto_chunk_rows(row_bytes: int, shard_rows: int) -> int:
    """Power-of-two rows per chunk making a chunk about `CHUNK_TARGET_BYTES` (at least 2, at most a shard).

    Large rows (SigLIP-base: 196 x 768 float16 = 301 KB) get 2-row chunks, which read random
    windows fastest; tiny rows get large chunks so per-chunk overhead does not dominate.
    """
    rows = 2
    while rows * row_bytes < CHUNK_TARGET_BYTES and rows * 2 <= shard_rows:
        rows *= 2
    while shard_rows % rows:
        rows //= 2
    return max(rows, 1)


class DamagedStoreError(PhrvlaError):
    """A store file is missing, truncated or corrupt; `phrvla-inspect --check` reports it as a problem."""


class StoreExistsError(PhrvlaError):
    """`TargetStore.create` found its path taken: another run created a store there meanwhile."""


def damaged(path: Path, what: str, error: BaseException | None = None) -> DamagedStoreError:
    """The one-line error for a damaged part `what` of the store at `path`."""
    cause = f" ({type(error).__name__}: {_readable(error)})" if error is not None else ""
    return DamagedStoreError(
        f"target store {path} is damaged: {what}{cause}; delete the whole store (rm -r {path}) and run "
        "phrvla-precompute again, or restore it from a copy"
    )


def _readable(error: BaseException) -> str:
    """The first line of an error, without the raw checksum bytes zarr appends to a mismatch."""
    return re.sub(r"\. Stored: b.*", "", first_line(error))


def writer_lock(path: str | Path) -> Path:
    """The file of the store's writer lock: a hidden sibling, so it guards the path while the store is created,
    resumed or replaced (a lock inside the store would not outlive its replacement). Symlinks are followed, so
    two spellings of one store share one lock."""
    return beside(path)


@contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Holds the writer lock of the store at `path` (existing or not; its parent directory is made): no second
    phrvla-precompute writes into it meanwhile (two writers of one shard lose each other's rows), nor while the
    Dask tasks of an earlier run may still write it (`phrvla.leases`). Where the lock file cannot be created, the
    store's own directory is locked (`phrvla.locks.exclusive`)."""
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    except OSError:  # nothing can be written there: the run stops on its own, with its own message
        yield
        return
    busy = (
        f"another phrvla-precompute is writing to {path} now; let it finish (then re-run to resume), or stop it "
        "first: two runs writing one store lose each other's rows"
    )
    with exclusive(writer_lock(path), busy, fallback=Path(path)):
        check_no_live_tasks(path)
        yield


def being_written(path: str | Path) -> bool:
    """True while a phrvla-precompute holds the writer lock of the store at `path`."""
    return held(writer_lock(path), fallback=Path(path))


def readers_lock(path: str | Path) -> Path:
    """The file of the store's readers lock: shared by the runs training on the store, exclusive while it is
    replaced (a resume writes no row a reader reads: it adds episodes, replacing shard files atomically)."""
    return beside(path, "readers")


def reading(path: str | Path):
    """Holds the store's readers lock for a run that reads its targets: no `--overwrite` replaces the store under
    it. Where the lock file can be neither created nor opened (e.g. a read-only mount), a warning says so."""
    if not Path(path).exists():  # said before the lock: its file could not be made beside a missing directory
        raise PhrvlaError(f"target store {path} does not exist")
    busy = f"a phrvla-precompute is replacing {path} now (--overwrite); let it finish, then train on the new store"
    unguarded = "a phrvla-precompute --overwrite that can write there could replace the store during this run"
    return shared(readers_lock(path), busy, unguarded=unguarded)


def being_read(path: str | Path) -> bool:
    """True while a phrvla-train holds the readers lock of the store at `path` (an `--overwrite` is refused)."""
    return held_shared(readers_lock(path))  # not while held exclusively: that is a replacement


def replacing(path: str | Path):
    """Holds the store's readers lock exclusively while the store at `path` is replaced (inside `writing`)."""
    busy = (
        f"a phrvla-train is reading {path} now; let it finish before replacing the store, or write the new "
        "targets to another --out"
    )
    return exclusive(readers_lock(path), busy)


def is_store(path: str | Path) -> bool:
    """True when `path` is a directory holding a phrvla target store."""
    meta = Path(path) / "zarr.json"
    return meta.is_file() and f'"{FORMAT}"' in meta.read_text(errors="replace")


def holds_store(path: str | Path) -> bool:
    """True when `path` is a store (`is_store`) or holds a store's own arrays (meta/complete, a camera's patch)
    whatever its root zarr.json holds: a store whose root metadata was lost or cut short, which `TargetStore.open`
    calls damaged, rather than some other directory."""
    p = Path(path)
    if is_store(p):
        return True
    if not (p / "meta" / "complete" / "zarr.json").is_file():
        return False
    return any((d / "patch" / "zarr.json").is_file() for d in p.iterdir() if d.is_dir())


def _lost_root(path: Path) -> str:
    """What is wrong with the root zarr.json of a directory that `holds_store` but is no `is_store`."""
    meta = path / "zarr.json"
    if not meta.exists():
        return "its root zarr.json is missing"
    if not meta.is_file() or not meta.read_text(errors="replace").strip():
        return "its root zarr.json is empty"
    return f"its root zarr.json has no format '{FORMAT}' (cut short or overwritten)"


class TargetStore:
    """A phrvla target store; build one with `TargetStore.create` or `TargetStore.open`."""

    def __init__(self, root: zarr.Group, path: Path, read_only: bool):
        self.root = root
        self.path = path
        self.read_only = read_only
        self.attrs: dict = dict(root.attrs)
        self._arrays: dict[tuple[str, str], zarr.Array] = {}  # opened once: each open reads its zarr.json
        self._validate()

    # -- construction ---------------------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        attrs: dict,
        episodes: list[Episode],
        num_frames: int,
        cameras: list[str],
        num_patches: int,
        dim: int,
        layout: StoreLayout,
    ) -> TargetStore:
        """Creates an empty store atomically: it is built beside `path` and renamed into place.

        Args:
            path: store directory; must not exist.
            attrs: root attributes (dataset, encoder, ...); format, version and layout are added.
            episodes: every episode of the dataset, in row order.
            num_frames: N, the dataset's total frame count.
            cameras: camera keys, one group each.
            num_patches: P, patch tokens per frame.
            dim: D, latent width.
            layout: chunking, compression and dtype.
        """
        path = Path(path)
        if "meta" in cameras:  # the store's own group
            raise PhrvlaError(
                "a camera named 'meta' cannot be stored: the store keeps its episode table under meta/; rename the "
                "dataset's feature, or leave it out with --cameras"
            )
        if path.exists():
            raise (StoreExistsError if is_store(path) else PhrvlaError)(f"{path} already exists")
        tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex[:8]}"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.mkdir()
        except OSError as e:
            raise PhrvlaError(f"cannot create the store at {path} ({e.strerror}); choose a writable --out") from e
        layout = layout.resolved(num_frames=num_frames, row_bytes=num_patches * dim * np.dtype(layout.dtype).itemsize)
        row_shard = layout.shard_rows
        try:
            root = zarr.create_group(
                store=LocalStore(tmp),
                zarr_format=3,
                attributes={
                    "format": FORMAT,
                    "format_version": FORMAT_VERSION,
                    **attrs,
                    "cameras": list(cameras),
                    "num_frames": num_frames,
                    "num_patches": num_patches,
                    "dim": dim,
                    "layout": asdict(layout),
                    "dtype": layout.dtype,
                },
            )
            meta = root.create_group("meta")
            delta_valid = np.ones(num_frames, dtype=bool)  # (N,)
            delta_valid[[e.last for e in episodes]] = False
            columns = {
                "episode_index": np.array([e.index for e in episodes], dtype=np.int64),
                "first_index": np.array([e.first for e in episodes], dtype=np.int64),
                "last_index": np.array([e.last for e in episodes], dtype=np.int64),
                "complete": np.zeros(len(episodes), dtype=bool),
                FRAMES_DIGEST: np.zeros(len(episodes), dtype=np.uint64),  # 0: not computed yet
            }
            for name, data in columns.items():
                # written even when all False, so a missing chunk file is damage (`phrvla-inspect --check`)
                meta.create_array(name, data=data, chunks=(max(len(episodes), 1),), config={"write_empty_chunks": True})
            meta.create_array("delta_valid", data=delta_valid, chunks=(min(num_frames, 1 << 20),))
            for cam in cameras:
                g = root.create_group(cam)
                for name in PATCH_ARRAYS:
                    g.create_array(
                        name,
                        shape=(num_frames, num_patches, dim),
                        dtype=layout.dtype,
                        chunks=(layout.chunk_rows, num_patches, dim),
                        shards=(row_shard, num_patches, dim),
                        compressors=layout.compressor(),
                        fill_value=np.nan,
                        dimension_names=("frame", "patch", "dim"),
                    )
                for name in MEAN_ARRAYS:
                    g.create_array(
                        name,
                        shape=(num_frames, dim),
                        dtype=layout.dtype,
                        chunks=(row_shard, dim),
                        compressors=layout.compressor(),
                        fill_value=np.nan,
                        dimension_names=("frame", "dim"),
                    )
            try:
                os.rename(tmp, path)
            except OSError as e:
                if e.errno not in (errno.EEXIST, errno.ENOTEMPTY) or not is_store(path):
                    raise
                raise StoreExistsError(f"another run created the store {path} meanwhile") from e
        except OSError as e:  # e.g. a full disk while its metadata is written
            full = e.errno in (errno.ENOSPC, errno.EDQUOT)
            advice = "free space or choose another --out" if full else "choose another --out"
            raise PhrvlaError(f"cannot create the store at {path} ({e.strerror or e}); {advice}") from e
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return cls.open(path, mode="r+")

    @classmethod
    def open(cls, path: str | Path, *, mode: str = "r") -> TargetStore:
        """Opens and validates a store; `mode` is "r" (read-only) or "r+" (resume writing)."""
        if mode not in ("r", "r+"):
            raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
        path = Path(path)
        if not path.exists():
            raise PhrvlaError(f"target store {path} does not exist")
        if not is_store(path):
            if holds_store(path):
                raise damaged(path, _lost_root(path))
            raise PhrvlaError(f"{path} is not a phrvla target store (no zarr.json with format '{FORMAT}')")
        try:
            root = zarr.open_group(store=LocalStore(path, read_only=mode == "r"), mode=mode, zarr_format=3)
        except PermissionError as e:
            raise PhrvlaError(f"cannot open target store {path}: {e}") from e
        except Exception as e:  # e.g. a root zarr.json cut short
            raise damaged(path, "its root zarr.json cannot be read", e) from e
        return cls(root, path, read_only=mode == "r")

    def _validate(self) -> None:
        a = self.attrs
        where = f"target store {self.path}"
        if a.get("format") != FORMAT:
            raise PhrvlaError(f"{where} is not a phrvla target store")
        version = a.get("format_version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise damaged(self.path, f"its format_version {json.dumps(version)} is not a version number")
        if version > FORMAT_VERSION:
            raise PhrvlaError(
                f"{where} has format version {version}, newer than this phrvla reads ({FORMAT_VERSION}); upgrade phrvla"
            )
        missing = [
            k
            for k in ("dataset", "encoder", "cameras", "num_frames", "num_patches", "dim", "dtype", "layout")
            if k not in a
        ]
        for table, keys in ROOT_TABLES.items():  # what every phrvla-made store records (was: a KeyError, later)
            if table in a and not isinstance(a[table], dict):
                raise damaged(self.path, f"its root attribute {table} is {json.dumps(a[table])[:40]}, not a table")
            missing += [f"{table}.{k}" for k in keys if table in a and k not in a[table]]
        if missing:
            raise damaged(self.path, f"its root attributes lack {', '.join(missing)}")
        if a["dtype"] not in DTYPES:
            raise damaged(self.path, f"its dtype {json.dumps(a['dtype'])} is neither float16 nor float32")
        if version >= 3 and FRAMES_DIGEST not in self.root.get("meta", {}):
            raise DamagedStoreError(
                f"{where} is incomplete: missing 'meta/{FRAMES_DIGEST}'; recreate it with --overwrite"
            )
        n, p, d = a["num_frames"], a["num_patches"], a["dim"]

        def array(group: str, name: str):
            try:
                return self.root[group][name]
            except KeyError as e:  # named in full: every camera has arrays of these names
                missing = f"'{group}/{name}'" if group in self.root else f"'{group}'"
                raise DamagedStoreError(
                    f"{where} is incomplete: missing {missing}; recreate it with --overwrite"
                ) from e
            except Exception as e:  # a broken zarr.json, an unreadable file
                raise damaged(self.path, "its array metadata cannot be read", e) from e

        lengths = {name: array("meta", name).shape for name in (*META_EPISODE_ARRAYS, "delta_valid")}
        latents = {(cam, name): array(cam, name) for cam in a["cameras"] for name in ARRAYS}
        num_eps = lengths["episode_index"][0]
        if any(lengths[k] != (num_eps,) for k in META_EPISODE_ARRAYS) or lengths["delta_valid"] != (n,):
            raise damaged(self.path, f"its meta arrays have inconsistent lengths {lengths}")
        for (cam, name), arr in latents.items():
            want = (n, p, d) if name in PATCH_ARRAYS else (n, d)
            if arr.shape != want:
                raise damaged(self.path, f"{cam}/{name} has shape {arr.shape}, expected {want}")
            dtype = arr.dtype
            if dtype != np.dtype(a["dtype"]):  # was: a reshape error on resume, false problems under --check
                raise damaged(self.path, f"{cam}/{name} holds {dtype}, but the store says {a['dtype']}")
        last = self.read("meta", "last_index")
        if num_eps and int(last[-1]) + 1 != n:
            raise damaged(self.path, f"its episodes end at row {int(last[-1])}, but it has {n} rows")
        index, first = self.read("meta", "episode_index"), self.read("meta", "first_index")  # (E,) each
        tiled = num_eps == 0 or (first[0] == 0 and (first[1:] == last[:-1] + 1).all() and (last >= first).all())
        if not tiled or len(set(index.tolist())) != num_eps or (index < 0).any():  # e.g. a lost chunk, read as 0s
            raise damaged(  # (was: every episode taken to start at row 0, training across episode boundaries)
                self.path,
                "its episode table (meta/episode_index, first_index, last_index) does not list distinct "
                "episodes tiling its rows in order",
            )

    # -- properties -------------------------------------------------------------------------------------------------
    @property
    def cameras(self) -> list[str]:
        return list(self.attrs["cameras"])

    @property
    def num_frames(self) -> int:
        return int(self.attrs["num_frames"])

    @property
    def layout(self) -> StoreLayout:
        return StoreLayout(**{"cname": "zstd", **self.attrs["layout"]})  # version 1 stores were zstd

    def episodes(self) -> list[Episode]:
        """The store's episode table (tasks are not stored and come back empty)."""
        idx, first, last = (self.read("meta", name) for name in ("episode_index", "first_index", "last_index"))
        return [Episode(int(i), int(a), int(b), ()) for i, a, b in zip(idx, first, last, strict=True)]

    def complete(self) -> np.ndarray:
        """Per-episode completion flags, (E,) bool, in the order of `episodes()`."""
        return self.read("meta", "complete")

    def read(self, group: str, name: str, rows: slice = slice(None)) -> np.ndarray:
        """Rows of array `group/name` (a camera's or `meta`); a damaged file is a `DamagedStoreError`."""
        try:
            return self._open(group, name)[rows]
        except Exception as e:  # a truncated or corrupt chunk: zarr raises codec errors of every kind
            raise damaged(self.path, f"reading {group}/{name} failed", e) from e

    def filled_rows(self, complete: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: rows whose episode is complete (by the flags `complete` read before; None: read them now)."""
        done = np.zeros(self.num_frames, dtype=bool)
        for e, ok in zip(self.episodes(), self.complete() if complete is None else complete, strict=True):
            if ok:
                done[e.first : e.last + 1] = True
        return done

    def file_rows(self, group: str, name: str) -> int:
        """Rows per file of array `group/name`: a shard's (patch arrays), a chunk's (unsharded: mean arrays)."""
        arr = self._open(group, name)
        return (arr.shards or arr.chunks)[0]

    def file_key(self, group: str, name: str, k: int) -> str:
        """The file of array `group/name` holding rows from k x `file_rows` on, relative to the array: c/k/0/0."""
        return "/".join(["c", str(k)] + ["0"] * (self._open(group, name).ndim - 1))

    def lost_files(self, group: str, name: str, required: np.ndarray) -> dict[int, str]:
        """Files k of array `group/name` holding rows where `required` ((N,) bool) is True that are missing, or too
        short to hold a shard index, with what is wrong: zarr reads both as NaN fill, not as damage."""
        arr, rows = self._open(group, name), self.file_rows(group, name)
        index_bytes = 16 * (rows // arr.chunks[0]) + 4 if arr.shards else 1  # (offset, nbytes) pairs and a crc32c
        lost = {}
        for k in np.unique(np.flatnonzero(required) // rows).tolist():
            try:
                size = (self.path / group / name / self.file_key(group, name, k)).stat().st_size
            except FileNotFoundError:
                lost[k] = "missing"
                continue
            if size < index_bytes:
                lost[k] = f"truncated ({size} bytes)"
        return lost

    def array(self, camera: str, name: str) -> zarr.Array:
        if camera not in self.cameras:
            raise PhrvlaError(
                f"camera '{camera}' is not in target store {self.path}; it has: {', '.join(self.cameras)}"
            )
        return self.root[camera][name]

    # -- writing ------------------------------------------------------------------------------------------------------
    def write_rows(self, camera: str, start: int, rows: dict[str, np.ndarray]) -> None:
        """Writes rows `start..start+T-1` of every array of a camera (each shard file is replaced atomically), and
        syncs the files written to the disk (fsync), so that a flag set after it never outlives its rows."""
        self._check_writable()
        for i, name in enumerate(ARRAYS):
            if i == 2:
                crash_point("write")
            self._open(camera, name)[start : start + len(rows[name])] = rows[name]
        self._sync_rows(camera, start, start + len(rows[ARRAYS[0]]) - 1)

    def mark_complete(self, positions: list[int], digests: list[int] | None = None) -> None:
        """Marks episodes (positions in `episodes()`) complete; call only after their rows are written
        (`write_rows` syncs them). `digests`: the episodes' `LeRobotSource.frames_digest`, synced before the flags
        (stores of format version 3); the flags are synced last: after a power loss or an OS crash too, a
        complete episode's rows and digest are on disk."""
        self._check_writable()
        crash_point("mark")
        try:
            if digests is not None and self.records_frames:  # on the disk before the flags that vouch for them
                recorded = self.read("meta", FRAMES_DIGEST)
                recorded[positions] = digests
                self._open("meta", FRAMES_DIGEST)[:] = recorded
                self._sync_files([self.path / "meta" / FRAMES_DIGEST / "c" / "0"], self.path / "meta")
            flags = self.complete()
            flags[positions] = True
            self._open("meta", "complete")[:] = flags
            self._sync_files([self.path / "meta" / "complete" / "c" / "0"], self.path / "meta")
        except OSError as e:
            raise PhrvlaError(
                f"marking episodes complete in {self.path} failed ({e.strerror or e}); completed episodes are kept, "
                "fix the cause and re-run the same command"
            ) from e

    @property
    def records_frames(self) -> bool:
        """Whether the store records each complete episode's frames digest (format version 3 on)."""
        return FRAMES_DIGEST in self.root["meta"]

    def changed_frames(self, src) -> list[int]:
        """Indices of the complete episodes whose frames in `src` are not those their rows were computed from
        (re-encoded or re-recorded in place); [] for older stores."""
        if not self.records_frames or not set(self.cameras) <= set(src.cameras):
            return []  # an older store; or another dataset, which its fingerprint tells
        recorded, done, episodes = self.read("meta", FRAMES_DIGEST), self.complete(), self.episodes()
        changed = []
        for i in range(len(episodes)):
            if done[i] and recorded[i]:  # 0: not recorded (a header that could not be read whole)
                now = src.frames_digest(episodes[i].index, self.cameras)
                if now and now != int(recorded[i]):  # 0 now: a video missing or cut short, which decoding says
                    changed.append(episodes[i].index)
        return changed

    def _sync_rows(self, camera: str, first: int, last: int) -> None:
        """fsync of every shard (or chunk) file of a camera's arrays that holds a row of `first..last`."""
        for name in ARRAYS:
            rows = self.file_rows(camera, name)
            files = [
                self.path / camera / name / self.file_key(camera, name, k)
                for k in range(first // rows, last // rows + 1)
            ]
            self._sync_files(files, self.path / camera / name)

    @staticmethod
    def _sync_files(files: list[Path], top: Path) -> None:
        """fsync of `files` that exist, then of the directories from theirs up to `top` (the renames that replaced
        the files, the directories made for new ones)."""
        dirs = set()
        for f in files:
            dirs |= {d for d in f.parents if d == top or top in d.parents}
        for f in [*files, *sorted(dirs, key=lambda d: -len(d.parts))]:
            try:
                fd = os.open(f, os.O_RDONLY)
            except FileNotFoundError:  # a shard of rows all NaN fill is never written
                continue
            try:
                os.fsync(fd)
            except OSError as e:  # a filesystem that cannot sync (a directory, e.g.) says so; a failed write raises
                if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
                    raise
            finally:
                os.close(fd)

    def _open(self, group: str, name: str) -> zarr.Array:
        key = (group, name)
        if key not in self._arrays:
            self._arrays[key] = self.root[group][name]
        return self._arrays[key]

    def _check_writable(self) -> None:
        if self.read_only:
            raise PhrvlaError(f"target store {self.path} is open read-only")


def _round_up(n: int, k: int) -> int:
    return max(k, -(-n // k) * k)
