"""Stage one: run a frozen encoder once over every frame and write the target store.

Three stages run concurrently, joined by bounded queues (a DataLoader's and the writer's):

    decode workers (lerobot/torchcodec, preprocess)  ->  main loop (encode, Δ)  ->  write thread (zarr)

Frames are batched across episode and camera boundaries so the encoder always sees full batches.
An episode is marked complete only after every camera's rows of it are on disk, so a run killed
at any moment resumes by recomputing just the incomplete episodes.
"""

from __future__ import annotations

import functools
import glob
import logging
import math
import os
import shutil
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from phrvla import __version__
from phrvla.dataset import Episode, LeRobotSource, recorded_elsewhere
from phrvla.encoders import FrameEncoder, load_encoder
from phrvla.errors import PhrvlaError, check_device, first_line, listed, naming_out_of_memory
from phrvla.faults import crash_point
from phrvla.paths import enclosing_data, writable_dir
from phrvla.store import (
    ARRAYS,
    DamagedStoreError,
    StoreExistsError,
    StoreLayout,
    TargetStore,
    holds_store,
    is_store,
    replacing,
    writing,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PrecomputeConfig:
    """Everything `phrvla-precompute` needs."""

    dataset: str  # LeRobot repo id (its identity; also the hub id when root is None)
    out: Path  # target store directory (STORE.zarr)
    encoder: str = "siglip"  # registered encoder name
    root: Path | None = None  # local dataset directory; None: lerobot's cache or the hub
    encoder_path: str | None = None  # hub id or directory; None: the encoder's default checkpoint
    cameras: tuple[str, ...] | None = None  # camera keys; None: a resumed store's, else every camera
    episodes: str | None = None  # episode spec like "0-9,15"; None: all
    batch_size: int = 32  # frames per encoder forward
    device: str = "cpu"  # "cpu" or "cuda" (bf16 autocast)
    overwrite: bool = False  # replace a store made with another dataset, encoder or camera set
    layout: StoreLayout = field(default_factory=StoreLayout)
    # StoreLayout fields the user set: resuming refuses a store laid out otherwise (dtype is always compared)
    layout_given: tuple[str, ...] = ()
    piece_frames: int = 64  # frames per decode call (one transfer from a decode worker each)
    num_prefetch: int = 8  # decoded pieces queued ahead of the encoder, over all workers
    # DataLoader decode processes per encoder (0: decode in-process); None: min(4, cores) in a single process,
    # 0 in a Dask worker (its parallelism is the cluster's)
    num_decode_workers: int | None = None
    num_threads: int | None = None  # torch intra-op threads of the encoder on CPU (per Dask worker); None: torch's
    progress: bool = True  # tqdm progress bar
    num_workers: int | None = None  # Dask LocalCluster worker processes, 1 thread each; None: no Dask
    scheduler: str | None = None  # address of an existing Dask scheduler (e.g. tcp://host:8786); None: no Dask
    connect_timeout: float = 10.0  # seconds to reach --scheduler before giving up

    def __post_init__(self):
        if self.batch_size <= 0:
            raise PhrvlaError(f"--batch-size must be positive, got {self.batch_size}")
        if self.piece_frames <= 0 or self.num_prefetch <= 0:
            raise PhrvlaError("piece_frames and num_prefetch must be positive")
        if self.num_decode_workers is not None and self.num_decode_workers < 0:
            raise PhrvlaError(f"--decode-workers must be at least 0, got {self.num_decode_workers}")
        if self.num_workers is not None and self.num_workers <= 0:
            raise PhrvlaError(f"--workers must be positive, got {self.num_workers}")
        cores = os.cpu_count() or 1
        if self.num_workers is not None and self.num_workers > 4 * cores:  # e.g. a typo: each loads the encoder
            raise PhrvlaError(
                f"--workers {self.num_workers} is more than 4 x the {cores} cores here, and every worker loads its own "
                "encoder; a local cluster gains nothing past the core count (use --scheduler for several machines)"
            )
        if self.num_workers is not None and self.num_workers > cores:
            log.warning(
                "--workers %d on %d cores: the workers share the cores, and each holds its own encoder in memory",
                self.num_workers, cores,
            )  # fmt: skip
        if self.num_workers is not None and self.scheduler is not None:
            raise PhrvlaError(
                "--workers starts a local Dask cluster and --scheduler uses an existing one; pass only one"
            )
        if not 0 < self.connect_timeout < math.inf:  # also refuses NaN
            raise PhrvlaError(f"--scheduler-timeout must be positive, got {self.connect_timeout}")
        if self.num_threads is not None and self.num_threads <= 0:
            raise PhrvlaError(f"--threads must be positive, got {self.num_threads}")
        check_device(self.device)


@dataclass
class PrecomputeReport:
    """What a run did."""

    store: Path
    episodes_total: int  # selected episodes
    episodes_skipped: int  # already complete before this run
    episodes_done: int  # completed by this run
    frames_encoded: int  # frames x cameras through the encoder
    seconds: float  # whole run, loading included
    pipeline_seconds: float  # decode + encode + write
    failures: list[str] = field(default_factory=list)

    @property
    def fps(self) -> float:
        """Frames (x cameras) per second of the pipeline, loading excluded."""
        return self.frames_encoded / max(self.pipeline_seconds, 1e-9)


# -- store identity -------------------------------------------------------------------------------------------------
LAYOUT_FLAGS = {"chunk_rows": "--chunk-rows", "shard_rows": "--shard-rows", "cname": "--compressor"}


def _layout_mismatch(store: TargetStore, layout: StoreLayout, given: tuple[str, ...]) -> str | None:
    """How the store's layout differs from the explicitly given fields of `layout` (resolved as `create` would)."""
    a = store.attrs
    itemsize = np.dtype(a["dtype"]).itemsize
    want = layout.resolved(num_frames=store.num_frames, row_bytes=a["num_patches"] * a["dim"] * itemsize)
    for key, flag in LAYOUT_FLAGS.items():
        if key in given and getattr(want, key) != getattr(store.layout, key):
            return (
                f"{key} {getattr(store.layout, key)}, this run asks for {getattr(want, key)} "
                f"(drop {flag} to resume into it)"
            )
    return None


def _identity_mismatch(store: TargetStore, src: LeRobotSource, cameras: list[str], cfg: PrecomputeConfig) -> str | None:
    a, dataset = store.attrs, src.identity()
    if a["dataset"]["fingerprint"] != dataset["fingerprint"]:
        old = a["dataset"]

        def size(d: dict) -> str:  # a dataset recorded into again (more episodes) shows here
            return f"{d['total_frames']} frames, {d.get('total_episodes', '?')} episodes"

        return (  # the roots too: the same repo id at another --root is the usual mistake
            f"dataset {old['repo_id']} at {old['root']} ({old['fingerprint'][:19]}, {size(old)}), "
            f"this run reads {dataset['repo_id']} at {dataset['root']} ({dataset['fingerprint'][:19]}, {size(dataset)})"
        )
    if sorted(a["cameras"]) != sorted(cameras):
        return f"cameras {', '.join(a['cameras'])}, this run asks for {', '.join(cameras)}"
    if a["dtype"] != cfg.layout.dtype:
        return f"dtype {a['dtype']}, this run asks for {cfg.layout.dtype}"
    return _layout_mismatch(store, cfg.layout, cfg.layout_given) or _frames_mismatch(store, src)


def _frames_mismatch(store: TargetStore, src: LeRobotSource) -> str | None:
    changed = store.changed_frames(src)
    if not changed:
        return None
    return (
        f"other frames of episodes {listed(changed)}: their video or image files have changed since "
        f"(re-encoded or re-recorded){recorded_elsewhere(store.attrs['dataset'], src.root)}"
    )


def mark_with_frames(store: TargetStore, src: LeRobotSource, positions: list[int]) -> None:
    """Marks episodes complete, recording the frames they were computed from (`LeRobotSource.frames_digest`)."""
    episodes = store.episodes()
    store.mark_complete(positions, [src.frames_digest(episodes[p].index, store.cameras) for p in positions])


def _encoder_mismatch(store: TargetStore, info: dict) -> str | None:
    e = store.attrs["encoder"]
    for key in ("name", "weights_sha256", "config_sha256", "image_size", "num_patches", "dim"):
        if key == "config_sha256" and key not in e:  # stores made before session 11 lack it; the others are
            continue  # required when the store opens (was: any key absent skipped, so other weights resumed it)
        if e[key] != info[key]:
            return (
                f"encoder {e['name']} from {e['checkpoint']} ({key} {e[key]}), "
                f"this run has {info['name']} from {info['checkpoint']} ({key} {info[key]})"
            )
    return None


def _refuse(out: Path, why: str) -> PhrvlaError:
    return PhrvlaError(f"{out} was made with {why}; pass --overwrite to replace it, or choose another --out")


def _check_files_present(src: LeRobotSource, episodes: list[Episode], cameras: list[str]) -> None:
    """Refuses a selection none of whose episodes has all the files of `cameras`' frames (was: an empty store,
    every episode failed); an episode missing a file while others are whole fails alone, as a damaged one does."""
    files = src.episode_files([e.index for e in episodes], cameras)
    gone = {p for p in set().union(*files.values()) if not p.is_file()}
    if gone and all(gone.intersection(f) for f in files.values()):
        first = min(gone)
        more = f" (and {len(gone) - 1} more)" if len(gone) > 1 else ""
        raise PhrvlaError(
            f"dataset {src.root} is incomplete: {first.relative_to(src.root)}{more} is missing, so none of the "
            f"{len(episodes)} selected episodes can be encoded; restore the files from the dataset's source, or fix "
            "the paths in meta/info.json"
        )


def _check_out_path(out: Path) -> None:
    inside = enclosing_data(out)
    if inside:  # replacing or re-recording that would delete this store
        raise PhrvlaError(f"--out {out} is inside {inside}; choose a path outside it")
    if not out.exists():  # under a file, or where nothing can be written: said before the encoder loads
        writable_dir(out, "--out", create=False)
    elif not holds_store(out):  # a store, damaged or not, is refused or replaced later
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # an empty directory is as good as none
            return
        raise PhrvlaError(
            f"--out {out} exists and is not a phrvla target store; choose another path (phrvla never deletes it, "
            "even with --overwrite)"
        )


# -- the three stages -----------------------------------------------------------------------------------------------
class _Pieces(torch.utils.data.Dataset):
    """Pieces of `piece_frames` frames of one episode and camera, decoded and preprocessed.

    Read through a `DataLoader` in order, so decoding and preprocessing run in worker processes
    ahead of the encoder (torchcodec holds the GIL, so threads would not overlap with it).
    """

    def __init__(self, src: LeRobotSource, episodes: list[Episode], cameras: list[str], piece_frames: int, preprocess):
        self.src, self.preprocess = src, preprocess
        self.jobs = [
            (ep, cam, start, min(start + piece_frames, ep.length))
            for ep in episodes
            for cam in cameras
            for start in range(0, ep.length, piece_frames)
        ]

    def __len__(self) -> int:
        return len(self.jobs)

    def __getitem__(self, i: int) -> dict:
        ep, cam, start, stop = self.jobs[i]
        try:
            frames = self.src.decode(ep, cam, start, stop)  # (T, 3, H, W) uint8
        except Exception as e:  # corrupt or truncated video: report this episode, go on with the rest
            where = f"episode {ep.index}, camera {cam}, file {self.src.frames_file(ep, cam)}"
            err = f"{where}: {type(e).__name__}: {first_line(e)}"
            return {"job": i, "pixels": None, "error": err}
        return {"job": i, "pixels": self.preprocess(frames), "error": None}


def _guarded(stream):
    """Turns the death of a decode worker (killed, out of memory, crashed decoder) into a clear error."""
    while True:
        try:
            item = next(stream)
        except StopIteration:
            return
        except RuntimeError as e:
            if "DataLoader worker" not in str(e):
                raise
            raise PhrvlaError(
                f"a decode worker died ({str(e).splitlines()[0]}); completed episodes are kept: re-run the same "
                "command to resume (--decode-workers 0 decodes in-process, with less memory)"
            ) from e
        yield item


class _RowBuffer:
    """Buffers one camera's finished rows and hands whole shards to the write thread."""

    def __init__(self, camera: str, shard_rows: int, submit):
        self.camera, self.shard_rows, self.submit = camera, shard_rows, submit
        self.start = 0
        self.parts: list[dict[str, np.ndarray]] = []
        self.num_rows = 0

    @property
    def unflushed_start(self) -> float:
        """First row not yet handed to the writer (inf when the buffer is empty)."""
        return self.start if self.parts else float("inf")

    def add(self, start: int, rows: dict[str, np.ndarray]) -> None:
        if self.parts and start != self.start + self.num_rows:
            self.flush()  # not contiguous: write what we have
        if not self.parts:
            self.start = start
        self.parts.append(rows)
        self.num_rows += len(rows["patch"])
        end = self.start + self.num_rows
        cut = (end // self.shard_rows) * self.shard_rows
        if cut > self.start:
            self._emit(cut - self.start)

    def flush(self) -> None:
        if self.parts:
            self._emit(self.num_rows)

    def _emit(self, n: int) -> None:
        joined = {k: np.concatenate([p[k] for p in self.parts]) for k in ARRAYS}
        self.submit(self.camera, self.start, {k: v[:n] for k, v in joined.items()})
        rest = {k: v[n:] for k, v in joined.items()}
        self.start += n
        self.num_rows -= n
        self.parts = [rest] if self.num_rows else []


def _segment_rows(latents: torch.Tensor, dtype: str) -> dict[str, np.ndarray] | None:
    """Per-frame arrays of one episode and camera from its float32 latents s (T, P, D).

    Returns None when a value does not fit the storage dtype (it would be stored as inf).
    """
    mean = latents.mean(dim=1)  # (T, D), float32
    delta = torch.zeros_like(latents)  # (T, P, D); 0 at the episode's last frame
    torch.sub(latents[1:], latents[:-1], out=delta[:-1])
    delta_mean = torch.zeros_like(mean)  # (T, D)
    torch.sub(mean[1:], mean[:-1], out=delta_mean[:-1])
    store_dtype = getattr(torch, dtype)
    rows = {"patch": latents, "mean": mean, "delta_patch": delta, "delta_mean": delta_mean}
    rows = {k: v.to(store_dtype) for k, v in rows.items()}
    # |s| <= max/2 keeps s, its mean and every difference finite; only beyond it is each array checked
    safe = bool(latents.abs().max() <= torch.finfo(store_dtype).max / 2) if latents.numel() else True
    if not safe and not all(bool(torch.isfinite(v).all()) for v in rows.values()):
        return None
    return {k: v.numpy() for k, v in rows.items()}


class _Pipeline:
    """One precompute run over the episodes still to do."""

    def __init__(
        self,
        src: LeRobotSource,
        encoder: FrameEncoder,
        store: TargetStore,
        cfg: PrecomputeConfig,
        mark: Callable[[list[int]], None] | None = None,
        stop: Callable[[], bool] | None = None,
    ):
        self.src, self.encoder, self.store, self.cfg = src, encoder, store, cfg
        self.stop = stop  # asked between pieces: True ends the run after the writes in flight (a Dask task's lease)
        self.mark = mark or functools.partial(mark_with_frames, store, src)  # positions whose rows are durable
        self.cameras = store.cameras
        self.position = {e.index: i for i, e in enumerate(store.episodes())}
        self.writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="phrvla-write")
        self.jobs: deque[Future] = deque()
        self.job_seq = 0
        self.buffers = {c: _RowBuffer(c, store.layout.shard_rows, self._submit) for c in self.cameras}
        self.segments: dict[tuple[int, str], list[torch.Tensor]] = {}
        self.cameras_done: dict[int, int] = {}
        self.finished: list[Episode] = []  # all cameras encoded, rows maybe still buffered
        self.awaiting: deque[tuple[int, int]] = deque()  # (job seq that makes it durable, position)
        self.failed: dict[int, str] = {}
        self.num_done = 0

    # -- writing ----------------------------------------------------------------------------------------------------
    def _submit(self, camera: str, start: int, rows: dict[str, np.ndarray]) -> None:
        while len(self.jobs) >= 2:  # back-pressure: at most two writes in flight
            self._retire(block=True)
        self.jobs.append(self.writer.submit(self.store.write_rows, camera, start, rows))
        self.job_seq += 1

    def _retire(self, block: bool) -> None:
        """Collects finished writes (in order) and marks the episodes they made durable."""
        while self.jobs and (block or self.jobs[0].done()):
            job = self.jobs.popleft()
            try:
                job.result()
            except Exception as e:
                self._mark_written(self.job_seq - len(self.jobs) - 1)  # the writes before it (were: left unmarked)
                raise PhrvlaError(
                    f"writing {self.store.path} failed ({type(e).__name__}: {e}); completed episodes are kept, "
                    "fix the cause and re-run the same command"
                ) from e
            block = False
        self._mark_written(self.job_seq - len(self.jobs))

    def _mark_written(self, done_seq: int) -> None:
        """Marks the episodes whose rows the first `done_seq` writes made durable."""
        ready = []
        while self.awaiting and self.awaiting[0][0] <= done_seq:
            ready.append(self.awaiting.popleft()[1])
        if ready:
            self.mark(ready)
            self.num_done += len(ready)

    def _promote_finished(self) -> None:
        """Episodes whose rows have all been handed to the writer wait for that write to finish."""
        frontier = min(b.unflushed_start for b in self.buffers.values())
        keep = []
        for ep in self.finished:
            if ep.last < frontier:
                self.awaiting.append((self.job_seq, self.position[ep.index]))
            else:
                keep.append(ep)
        self.finished = keep

    # -- encoding ---------------------------------------------------------------------------------------------------
    def _take_output(self, key: tuple[Episode, str], latents: torch.Tensor) -> None:
        ep, cam = key
        if ep.index in self.failed:
            return
        parts = self.segments.setdefault((ep.index, cam), [])
        parts.append(latents)
        if sum(len(p) for p in parts) < ep.length:
            return
        latents = torch.cat(self.segments.pop((ep.index, cam)))  # (T, P, D) float32
        rows = _segment_rows(latents, self.store.layout.dtype)
        if rows is None and not bool(torch.isfinite(latents).all()):
            raise PhrvlaError(
                f"episode {ep.index}, camera {cam}: the encoder's latents are not finite (NaN or inf) even in "
                "float32; check the encoder checkpoint and its frames"
            )
        if rows is None:
            raise PhrvlaError(
                f"episode {ep.index}, camera {cam}: latents are not finite in {self.store.layout.dtype}; "
                "re-run with --dtype float32 into a new --out"
            )
        self.buffers[cam].add(ep.first, rows)
        self.cameras_done[ep.index] = self.cameras_done.get(ep.index, 0) + 1
        if self.cameras_done[ep.index] == len(self.cameras):
            self.finished.append(ep)
        self._promote_finished()

    def _run_batch(self, pending: deque, num_rows: int, bar: tqdm) -> None:
        pixels, owners = [], []
        while num_rows > 0:
            key, px = pending[0]
            take = min(num_rows, len(px))
            pixels.append(px[:take])
            owners.append((key, take))
            if take == len(px):
                pending.popleft()
            else:
                pending[0] = (key, px[take:])
            num_rows -= take
        with naming_out_of_memory(  # the message is made only when it is needed
            lambda why: (
                f"the encoder ran out of {self.encoder.device.type} memory on a batch of "
                f"{sum(n for _, n in owners)} frames ({why}); lower --batch-size and re-run to resume (complete "
                "episodes are kept)"
            )
        ):
            out = self.encoder.encode(torch.cat(pixels))  # (B, P, D) float32
        if out.shape[1:] != (self.encoder.info.num_patches, self.encoder.info.dim):  # zarr would cut or repeat them
            raise PhrvlaError(
                f"the encoder gave latents of shape {tuple(out.shape[1:])}, where the store holds "
                f"{(self.encoder.info.num_patches, self.encoder.info.dim)}: a frame of another size than the first "
                "frames? (complete episodes are kept)"
            )
        crash_point("encode")
        offset = 0
        for key, n in owners:
            self._take_output(key, out[offset : offset + n])
            offset += n
        bar.update(offset)
        self._retire(block=False)
        bar.set_postfix(episodes=f"{self.num_done}/{self.num_todo}", refresh=False)

    def run(self, episodes: list[Episode]) -> tuple[int, list[str]]:
        """Encodes `episodes`; returns (frames encoded, failure messages)."""
        self.num_todo = len(episodes)
        total = sum(e.length for e in episodes) * len(self.cameras)
        bar = tqdm(total=total, unit="frame", disable=not self.cfg.progress, dynamic_ncols=True, desc="precompute")
        pending: deque = deque()  # (key, preprocessed pixels)
        num_pending, encoded = 0, 0
        pieces = _Pieces(self.src, episodes, self.cameras, self.cfg.piece_frames, self.encoder.preprocessor())
        workers = self.cfg.num_decode_workers
        if workers is None:
            workers = min(4, os.cpu_count() or 1)
        loader = torch.utils.data.DataLoader(
            pieces,
            batch_size=None,
            num_workers=workers,
            prefetch_factor=max(1, self.cfg.num_prefetch // workers) if workers else None,
            pin_memory=self.encoder.device.type == "cuda",
        )
        stream = _guarded(iter(loader))
        try:
            stopped = (lambda: False) if self.stop is None else self.stop
            for item in stream:
                if stopped():
                    break  # the rows handed to the writer are made durable and marked below; buffered ones dropped
                crash_point("decode")
                ep, cam, _, _ = pieces.jobs[item["job"]]
                if item["error"] is not None:
                    self._fail(ep, item["error"])
                    continue
                if ep.index in self.failed:
                    continue
                px = item["pixels"]
                pending.append(((ep, cam), px))
                num_pending += len(px)
                while num_pending >= self.cfg.batch_size and not stopped():  # a stop ends the piece between batches
                    self._run_batch(pending, self.cfg.batch_size, bar)
                    num_pending -= self.cfg.batch_size
                    encoded += self.cfg.batch_size
                if stopped():
                    break
            if num_pending and not stopped():
                self._run_batch(pending, num_pending, bar)
                encoded += num_pending
            if not stopped():
                for b in self.buffers.values():
                    b.flush()
            self._promote_finished()
            while self.jobs:
                self._retire(block=True)
            self._retire(block=False)
            bar.set_postfix(episodes=f"{self.num_done}/{self.num_todo}")
        finally:
            stream.close()
            del stream  # stops the decode workers
            bar.close()
            self.writer.shutdown(wait=True)
        return encoded, [self.failed[k] for k in sorted(self.failed)]

    def _fail(self, ep: Episode, error: str) -> None:
        log.error("skipping %s", error)
        self.failed[ep.index] = error
        for cam in self.cameras:
            self.segments.pop((ep.index, cam), None)


# -- entry point ----------------------------------------------------------------------------------------------------
def check_encoder_output(
    encoder: FrameEncoder, src: LeRobotSource, cameras: list[str], episodes: list[Episode]
) -> None:
    """Encodes one frame of each camera, the first of the first selected episode that decodes (a damaged video
    fails its episode when the run reaches it): an encoder whose preprocessing and model disagree (a processor that
    resizes to another size than the model's, frames kept at their own aspect) is refused in one line before the
    store is made, rather than failing every batch or writing latents of another shape than the store records."""
    want, size = (encoder.info.num_patches, encoder.info.dim), tuple(encoder.info.image_size)
    preprocess = encoder.preprocessor()
    for cam in cameras:
        frames = None
        for ep in episodes[:3]:  # a few: one damaged episode is no reason to skip the check
            try:
                frames = src.decode(ep, cam, 0, 1)  # (1, 3, H, W) uint8
                break
            except Exception:  # as `_Pieces`: torchcodec and lerobot raise errors of their own
                continue
        if frames is None:
            continue
        where = f"encoder {encoder.info.checkpoint}: camera '{cam}''s first frame, {tuple(frames.shape[-2:])} pixels"
        try:
            pixels = preprocess(frames)
        except Exception as e:
            raise PhrvlaError(f"{where}: its processor fails on it ({type(e).__name__}: {first_line(e)})") from e
        where += f", preprocessed to {tuple(pixels.shape[1:])},"
        resize = f"; make its processor config resize and crop frames to the model's {size[0]} x {size[1]}"
        try:
            with naming_out_of_memory(
                lambda why: f"the encoder ran out of {encoder.device.type} memory on a single frame ({why})"
            ):
                got = tuple(encoder.encode(pixels).shape[1:])  # (P, D)
        except PhrvlaError:
            raise
        except Exception as e:  # e.g. position embeddings of another size than the processed frames' patches
            advice = resize if tuple(pixels.shape[-2:]) != size else ""  # else: not the processor's doing
            raise PhrvlaError(f"{where} fails on it ({type(e).__name__}: {first_line(e)}){advice}") from e
        if got != want:
            raise PhrvlaError(
                f"{where} gives {got[0]} latents of width {got[1]} for it, where its config makes {want[0]} of "
                f"{want[1]}{resize}"
            )


def open_or_create_store(cfg: PrecomputeConfig, src: LeRobotSource, cameras: list[str], info: dict) -> TargetStore:
    """Opens the store for resuming, or creates it; refuses a store of another dataset, encoder or camera set.

    Args:
        cfg: the run's configuration.
        src: the dataset.
        cameras: the selected camera keys.
        info: the encoder's `EncoderInfo.to_json()`.
    """
    _recover_killed_replacement(Path(cfg.out))
    dataset = src.identity()

    def create() -> TargetStore:
        attrs = {
            "dataset": dataset,
            "encoder": info,
            "phrvla_version": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        return TargetStore.create(
            cfg.out,
            attrs=attrs,
            episodes=src.episodes,
            num_frames=src.total_frames,
            cameras=cameras,
            num_patches=info["num_patches"],
            dim=info["dim"],
            layout=cfg.layout,
        )

    if not holds_store(cfg.out):
        try:
            return create()
        except StoreExistsError:  # a concurrent run created it first: resume into it if it matches
            log.info("%s was created by another run meanwhile", cfg.out)
    try:
        store = TargetStore.open(cfg.out, mode="r+")
    except DamagedStoreError as e:  # a store that cannot be opened: only --overwrite can replace it
        if not cfg.overwrite:
            raise _overwrite_hint(e) from e
        log.info("--overwrite: replacing %s (%s)", cfg.out, e)
        return _replace(cfg.out, None, create)
    why = _identity_mismatch(store, src, cameras, cfg) or _encoder_mismatch(store, info)
    if why is None:
        return store
    if not cfg.overwrite:
        raise _refuse(cfg.out, why)
    log.info("--overwrite: replacing %s (%s)", cfg.out, why)
    return _replace(cfg.out, store.attrs, create)


def _overwrite_hint(e: DamagedStoreError) -> DamagedStoreError:
    """A store that cannot be opened is what --overwrite replaces (a damaged chunk of an opened one it would not)."""
    return DamagedStoreError(f"{e}; --overwrite replaces a store that cannot be opened")


def _open_existing(out: Path) -> TargetStore:
    """The store at `out`, to compare with this run before the encoder loads."""
    try:
        return TargetStore.open(out)
    except DamagedStoreError as e:
        raise _overwrite_hint(e) from e


def _recover_killed_replacement(out: Path) -> None:
    """What a run killed (kill -9, power loss) while it replaced or created the store left beside `out`, under the
    writer lock (no other run is replacing or creating it now): the old store moved aside (`_swap`) goes back where
    no store took its place, and is otherwise kept and named; a creation's temporary directory is deleted (it never
    became a store)."""
    name = glob.escape(out.name)  # a name like run[1].zarr is not a pattern matching another store's
    asides = sorted(out.parent.glob(f".{name}.replaced-*"))
    if len(asides) == 1 and not out.exists() and is_store(asides[0]):
        os.rename(asides[0], out)
        log.warning("an --overwrite of %s was killed before its new store existed; the old store is back", out)
    else:  # a new store in place, or several killed replacements: which one to keep is the user's call
        for aside in asides:
            log.warning(
                "an --overwrite of %s was killed midway; a store it had moved aside is still at %s: move it back or "
                "delete it", out, aside,
            )  # fmt: skip
    for tmp in out.parent.glob(f".{name}.creating-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _replace(out: Path, attrs: dict | None, create: Callable[[], TargetStore]) -> TargetStore:
    """Replaces the store at `out` (root attributes `attrs`; None: a damaged one) by `create()`; the old one is
    deleted only after.

    The old store is moved aside to a hidden sibling first and moved back when creating fails or
    is interrupted, so no error or interrupt before the new store exists loses the old one.
    """
    out = Path(out)
    with replacing(out):  # no phrvla-train reads the old store meanwhile
        return _swap(out, attrs, create)


def _swap(out: Path, attrs: dict | None, create: Callable[[], TargetStore]) -> TargetStore:
    aside = out.parent / f".{out.name}.replaced-{uuid.uuid4().hex[:8]}"
    busy = PhrvlaError(f"another phrvla-precompute is replacing {out} at the same time; run one at a time")
    try:
        os.rename(out, aside)
    except FileNotFoundError:
        raise busy from None
    crash_point("aside")  # a kill here: the next run moves the old store back (`_recover_killed_replacement`)
    try:
        if attrs is not None and dict(TargetStore.open(aside).attrs) != attrs:  # another run's new store
            raise busy
        store = create()
        crash_point("replaced")
    except BaseException:
        try:
            os.rename(aside, out)
        except OSError:  # another run has put a store at `out` meanwhile: keep the old one where it is
            log.warning("the old store is kept at %s: %s is taken by another run's store", aside, out)
        raise
    try:
        shutil.rmtree(aside)
    except OSError as e:  # e.g. files a reader still holds open on a network filesystem
        log.warning("could not delete the replaced store at %s (%s); delete it by hand", aside, e)
    return store


def open_source(cfg: PrecomputeConfig) -> tuple[LeRobotSource, list[str], list[Episode]]:
    """Opens the dataset and checks the selection and `--out` before any encoder is loaded.

    Returns:
        The dataset (the caller closes it), the selected cameras and the selected episodes.
    """
    src = LeRobotSource(cfg.dataset, cfg.root)
    try:
        out = Path(cfg.out)
        _check_out_path(out)
        store = _open_existing(out) if holds_store(out) and not cfg.overwrite else None
        cameras = src.select_cameras(default_cameras(cfg, src, store))
        episodes = src.select_episodes(cfg.episodes)
        if store is not None:  # fail before loading a large encoder
            why = _identity_mismatch(store, src, cameras, cfg)
            if why:
                raise _refuse(out, why)
        src.check_frames(cameras)
        _check_files_present(src, episodes, cameras)
        lacking = [k for k in ("observation.state", "action") if k not in src.meta.features]
        if lacking:  # the store is fine, but the time spent on it would be lost on this dataset
            log.warning(
                "the dataset has no %s feature, which SmolVLA needs: phrvla-train will refuse it as it is "
                "(convert it so that the robot state is 'observation.state' and the actions 'action')",
                " or ".join(f"'{k}'" for k in lacking),
            )
    except BaseException:
        src.close()
        raise
    return src, cameras, episodes


def default_cameras(cfg: PrecomputeConfig, src: LeRobotSource, store: TargetStore | None) -> list[str] | None:
    """`--cameras`, else the cameras of the store a run resumes (made from this dataset), else None: every camera
    of the dataset. A store made without `--cameras` before image cameras were read holds the video ones only."""
    if cfg.cameras:
        return list(cfg.cameras)
    if store is not None and store.attrs["dataset"]["fingerprint"] == src.fingerprint():
        return list(store.cameras) if set(store.cameras) <= set(src.cameras) else None
    return None


def episodes_to_do(store: TargetStore, episodes: list[Episode]) -> list[Episode]:
    """The selected episodes that are not complete in `store` yet (says so when it resumes)."""
    position = {e.index: i for i, e in enumerate(store.episodes())}
    complete = store.complete()
    todo = [e for e in episodes if not complete[position[e.index]]]
    if len(todo) < len(episodes):
        log.info(
            "resuming %s: %d of %d selected episodes are already complete",
            store.path, len(episodes) - len(todo), len(episodes),
        )  # fmt: skip
    return todo


def finish_report(
    cfg: PrecomputeConfig,
    episodes: list[Episode],
    todo: list[Episode],
    result: tuple[int, list[str], int],
    t0: float,
    pipeline_seconds: float,
) -> PrecomputeReport:
    """The report of a run that started at `t0`; `result` is (frames encoded, failures, episodes made durable)."""
    encoded, failures, num_done = result
    return PrecomputeReport(
        store=Path(cfg.out),
        episodes_total=len(episodes),
        episodes_skipped=len(episodes) - len(todo),
        episodes_done=num_done,
        frames_encoded=encoded,
        seconds=time.perf_counter() - t0,
        pipeline_seconds=pipeline_seconds,
        failures=failures,
    )


def encode_episodes(
    src: LeRobotSource,
    encoder: FrameEncoder,
    store: TargetStore,
    cfg: PrecomputeConfig,
    episodes: list[Episode],
    *,
    mark: Callable[[list[int]], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> tuple[int, list[str], int]:
    """Encodes `episodes` into `store` with the in-process pipeline (decode workers, encoder, write thread).

    Args:
        src: the dataset.
        encoder: the loaded encoder.
        store: the store, open for writing.
        cfg: the run's configuration (batch size, threads, decode workers, progress).
        episodes: the episodes to encode.
        mark: called with store positions of episodes whose rows are all durable; None marks them
            complete in `store` (a Dask task collects them for the driver instead).
        stop: asked between pieces of frames; once True, the writes in flight finish, the episodes they complete
            are marked, and the rest is left (a Dask task whose driver stopped).

    Returns:
        (frames x cameras encoded, failure messages, episodes made durable).
    """
    pipeline = _Pipeline(src, encoder, store, cfg, mark, stop)
    threads = torch.get_num_threads()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    try:
        encoded, failures = pipeline.run(episodes)
    finally:
        torch.set_num_threads(threads)
    return encoded, failures, pipeline.num_done


def run_precompute(cfg: PrecomputeConfig, *, encoder: FrameEncoder | None = None) -> PrecomputeReport:
    """Runs stage one; resumes into an existing store of the same dataset, encoder and cameras.

    With `cfg.num_workers` or `cfg.scheduler` the episodes are encoded on a Dask cluster
    (`phrvla.distributed`); otherwise in this process.

    Args:
        cfg: the run's configuration.
        encoder: an already loaded encoder (benchmarks reuse one; single-process runs only); None
            loads `cfg.encoder`.
    """
    if Path(cfg.out).is_symlink():  # create, resume and replace the store the link points to, never the link
        cfg = replace(cfg, out=Path(cfg.out).resolve())
        log.info("--out is a link: writing %s", cfg.out)
    if cfg.num_workers is not None or cfg.scheduler is not None:
        if encoder is not None:
            raise ValueError("a preloaded encoder cannot be used on a Dask cluster")
        from phrvla.distributed import run_distributed

        return run_distributed(cfg)
    t0 = time.perf_counter()
    src, cameras, episodes = open_source(cfg)
    try:
        with writing(cfg.out):  # from before the store is opened, created or replaced to its last write
            encoder = encoder or load_encoder(cfg.encoder, cfg.encoder_path, cfg.device)
            check_encoder_output(encoder, src, cameras, episodes)
            store = open_or_create_store(cfg, src, cameras, encoder.info.to_json())
            todo = episodes_to_do(store, episodes)
            t1 = time.perf_counter()
            result = encode_episodes(src, encoder, store, cfg, todo)
            pipeline_seconds = time.perf_counter() - t1
    finally:
        src.close()
    return finish_report(cfg, episodes, todo, result, t0, pipeline_seconds)
