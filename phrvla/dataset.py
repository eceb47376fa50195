"""A LeRobot v3.0 dataset as phrvla reads it: episodes, cameras, a fingerprint, decoded frames.

Metadata comes from lerobot's `LeRobotDatasetMetadata`, video frames from lerobot's own cached torchcodec
decoders with `decode_video_frames_torchcodec`'s frame rule, image cameras' frames from the images in the data
files (`phrvla.image_frames`), so phrvla sees exactly the pixels that a `LeRobotDataset` item carries (as uint8).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import torch

from phrvla.errors import MissingPathError, PhrvlaError, first_line, listed
from phrvla.image_frames import DataFile, UnsupportedImages, decode_images

log = logging.getLogger(__name__)
CODEBASE_VERSION = "v3.0"
OPEN_DATA_FILES = 4  # data files each thread keeps open (the digests of finished episodes read behind the decode)
TOLERANCE_S = 1e-4  # LeRobotDataset's default timestamp tolerance
WRIST_LIKE = ("wrist", "gripper", "hand", "eye_in_hand")  # camera key parts of a wrist-mounted camera


def store_source(recorded: dict, repo_id: str | None = None, root: str | Path | None = None) -> LeRobotSource:
    """The dataset of a store (`recorded`: its `dataset` attribute), unless `--dataset` / `--root` name another.

    `root` alone: that directory (e.g. the dataset moved). `repo_id` alone: that repo id where lerobot finds it
    (its cache, or the hub), unless it is the recorded one, which stays at its recorded root.
    """
    if root is None and repo_id not in (None, recorded["repo_id"]):
        return LeRobotSource(repo_id)
    if root is None and not Path(recorded["root"]).exists():
        raise PhrvlaError(
            f"the store's dataset is not at {recorded['root']} any more; pass --root with its new location"
        )
    return LeRobotSource(repo_id or recorded["repo_id"], root or recorded["root"])


def recorded_elsewhere(recorded: dict, root: Path) -> str:
    """For a store whose frames differ from the dataset at `root`: "" where `root` is the dataset the store records
    (`recorded`, its `dataset` attribute); else a clause naming that one. Two recordings of one layout (fixed-length
    demonstrations) share a fingerprint, so their frames alone tell them apart: the message must not only say
    "re-encoded", whose remedy (--overwrite) would replace a good store."""
    was = Path(recorded["root"])
    try:
        if root.resolve() == was.resolve():
            return ""
    except OSError:
        pass
    there = ", still there" if (was / "meta" / "info.json").is_file() else ""
    return (
        f", or {root} is another recording than the store's dataset ({recorded['repo_id']} at {was}{there}): then "
        "give its --root"
    )


def hub_offline() -> bool:
    """HF_HUB_OFFLINE is set: lerobot cannot fetch a missing file of a dataset, only fail at it."""
    from huggingface_hub import constants

    return bool(constants.HF_HUB_OFFLINE)


@contextmanager
def fetching_missing(incomplete: str, repo_id: str) -> Iterator[None]:
    """Around a lerobot call that fetches a dataset's missing files from the hub (`incomplete`: the one line naming
    them, "" when none is missing). Offline that line is the error (lerobot would blame the hub: "... unset
    HF_HUB_OFFLINE"); online lerobot fetches them (a partial download repaired), and a failed fetch is that line."""
    if not incomplete:
        yield
        return
    if hub_offline():
        raise PhrvlaError(incomplete)
    log.warning("%s; lerobot fetches the missing files from the hub as '%s'", incomplete, repo_id)
    try:
        yield
    except Exception as e:
        raise PhrvlaError(f"{incomplete} (lerobot could not fetch them from the hub: {type(e).__name__})") from e


def drop_empty_image_dirs(root: str | Path) -> None:
    """Removes the empty `images/<camera>/` folders lerobot's writer leaves behind once it has encoded the videos."""
    images = Path(root) / "images"
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        for path in sorted(images.rglob("*"), reverse=True):  # deepest first
            path.rmdir()
        images.rmdir()


def wrist_like(camera: str) -> bool:
    """The camera key names a wrist-mounted (gripper, hand, eye-in-hand) camera: the paper's target camera."""
    return any(w in camera.lower() for w in WRIST_LIKE)


@dataclass(frozen=True)
class Episode:
    """One episode: its index and its global frame rows `first..last` (inclusive)."""

    index: int
    first: int
    last: int
    tasks: tuple[str, ...]

    @property
    def length(self) -> int:
        return self.last - self.first + 1


@dataclass(frozen=True)
class Camera:
    """A visual feature of the dataset."""

    key: str
    height: int
    width: int
    stored_as: str  # "video" or "image"
    codec: str | None


def _load_metadata(repo_id: str, root: Path | None):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.constants import HF_LEROBOT_HOME

    local = root if root is not None else HF_LEROBOT_HOME / repo_id
    if root is not None:
        if not root.exists():
            raise MissingPathError(
                f"dataset root {root} does not exist; pass --root with a LeRobot v3.0 dataset directory"
            )
        if not (root / "meta" / "info.json").is_file():
            raise MissingPathError(
                f"{root} is not a LeRobot dataset (no meta/info.json); pass --root with a LeRobot v3.0 dataset"
            )
    if (local / "meta" / "info.json").is_file():
        info = _read_info(local)
        version = info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise PhrvlaError(
                f"{local} is a LeRobot {version} dataset, phrvla reads {CODEBASE_VERSION}; convert it with "
                "`python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`"
            )
        if not info.get("total_episodes") or not (local / "meta" / "episodes").is_dir():
            raise PhrvlaError(f"dataset {local} has no episodes; record or convert some first")
        fps = info.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps < float("inf") or fps != int(fps):
            raise PhrvlaError(  # a fraction was truncated (0.1 recorded as 0, 10.5 as 10)
                f"{local / 'meta' / 'info.json'}: fps must be a positive whole number, as LeRobot records it, got "
                f"{fps!r}; repair it"
            )
        missing = [p for p in ("tasks.parquet", "episodes/*/*.parquet") if not any((local / "meta").glob(p))]
        incomplete = (
            f"dataset {local} is incomplete: no meta/{missing[0]}; restore it from the dataset's source, or download "
            "or record the dataset again"
            if missing
            else ""
        )
        try:
            with fetching_missing(incomplete, repo_id):
                return LeRobotDatasetMetadata(repo_id, root=local)
        except PhrvlaError:
            raise
        except Exception as e:  # a malformed dataset: name it, do not dump lerobot's traceback
            raise PhrvlaError(f"cannot read LeRobot metadata of {local}: {type(e).__name__}: {e}") from e
    try:  # not on disk: let lerobot fetch it from the hub, metadata and videos
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        return LeRobotDataset(repo_id, root=root).meta
    except Exception as e:
        raise MissingPathError(
            f"dataset '{repo_id}' is not at {local} and could not be fetched from the hub "
            f"({type(e).__name__}); pass --root with a local LeRobot v3.0 dataset"
        ) from e


def _read_info(root: Path) -> dict:
    """The dataset's meta/info.json, refused in one line when it is not a JSON object."""
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PhrvlaError(f"cannot read {path} ({type(e).__name__}: {e}); repair or re-convert the dataset") from e
    if not isinstance(info, dict):
        raise PhrvlaError(f"{path} is not a JSON object; repair or re-convert the dataset")
    return info


def mp4_header_sha(path: Path) -> str | None:
    """sha256 of an MP4 file's `ftyp` and `moov` boxes: its sample tables, which any re-encode changes. lerobot
    writes them first (faststart), so a file cut short after them keeps them. None when the file cannot be read
    or its `moov` box is not there whole (cut short inside it, or not an MP4)."""
    try:
        with path.open("rb") as f:
            total, pos, h = os.fstat(f.fileno()).st_size, 0, hashlib.sha256()
            while pos + 8 <= total:
                f.seek(pos)
                size, kind = int.from_bytes(f.read(4), "big"), f.read(4)
                head = 8
                if size == 1:  # a 64-bit box size follows
                    size, head = int.from_bytes(f.read(8), "big"), 16
                elif size == 0:  # the box runs to the end of the file
                    size = total - pos
                if size < head or pos + size > total:
                    return None
                if kind in (b"ftyp", b"moov"):
                    f.seek(pos)
                    h.update(f.read(size))
                    if kind == b"moov":
                        return h.hexdigest()
                pos += size
    except OSError:
        return None
    return None


def _readable_parquet(path: Path) -> bool:
    try:
        pq.read_metadata(path)
    except (pa.ArrowException, OSError):
        return False
    return True


class LeRobotSource:
    """Read-only view of a LeRobot v3.0 dataset for precomputing targets.

    Args:
        repo_id: the dataset's repo id (its identity; also the hub id when `root` is missing).
        root: local dataset directory; None means lerobot's cache (`HF_LEROBOT_HOME/repo_id`).
    """

    def __init__(self, repo_id: str, root: str | Path | None = None):
        self.repo_id = repo_id
        self.meta = _load_metadata(repo_id, Path(root).expanduser() if root is not None else None)
        self.root = Path(self.meta.root).resolve()
        self.fps = int(self.meta.fps)
        self.total_frames = int(self.meta.total_frames)
        self.episodes = self._read_episodes()
        self._by_index = {e.index: e for e in self.episodes}
        self.cameras = self._read_cameras()
        self._timestamps = self._read_timestamps()
        self._video_offsets, self._video_paths = self._read_videos()
        self._data_paths = self._read_data_paths()  # per episode: the data file with its image cameras' frames
        self._headers: dict[Path, str | None] = {}  # each video file's `mp4_header_sha` (`frames_digest`)
        self._local = threading.local()  # one decoder cache per thread: torchcodec decoders are not shared
        self._caches: list = []
        self._caches_lock = threading.Lock()

    def _read_episodes(self) -> list[Episode]:
        eps = self.meta.episodes
        if eps is None or len(eps) == 0:
            raise PhrvlaError(f"dataset {self.root} has no episodes; record or convert some first")
        cols = eps.select_columns(["episode_index", "dataset_from_index", "dataset_to_index", "tasks"]).to_dict()
        episodes = [
            Episode(index=int(i), first=int(a), last=int(b) - 1, tasks=tuple(t))
            for i, a, b, t in zip(
                cols["episode_index"], cols["dataset_from_index"], cols["dataset_to_index"], cols["tasks"], strict=True
            )
        ]
        listed = [e.index for e in episodes]
        if listed != list(range(len(episodes))):  # lerobot looks an episode up by position (`meta.episodes[i]`)
            wrong = next(i for i, index in enumerate(listed) if index != i)
            raise PhrvlaError(
                f"dataset {self.root} lists episode {listed[wrong]} in row {wrong} of its episode table; lerobot "
                f"0.4.4 needs episodes 0..{len(listed) - 1} in order (it finds an episode by its position): "
                "renumber the episodes and re-run"
            )
        episodes.sort(key=lambda e: e.first)
        expected = 0
        for e in episodes:
            if e.first != expected or e.length <= 0:
                raise PhrvlaError(
                    f"dataset {self.root} is inconsistent: episode {e.index} starts at frame {e.first}, "
                    f"expected {expected}"
                )
            expected = e.last + 1
        if expected != self.total_frames:
            raise PhrvlaError(
                f"dataset {self.root} is inconsistent: episodes cover {expected} frames, "
                f"info.json says {self.total_frames}"
            )
        return episodes

    def _read_cameras(self) -> dict[str, Camera]:
        cams = {}
        for key in self.meta.camera_keys:
            ft = self.meta.features[key]
            names = list(ft.get("names") or [])
            shape = dict(zip(names, ft["shape"], strict=False)) if names else {}
            h = int(shape.get("height", ft["shape"][0]))
            w = int(shape.get("width", ft["shape"][1]))
            codec = (ft.get("info") or {}).get("video.codec")
            cams[key] = Camera(key=key, height=h, width=w, stored_as=ft["dtype"], codec=codec)
        return cams

    def _read_videos(self) -> tuple[dict[tuple[int, str], float], dict[tuple[int, str], Path]]:
        """Per (episode, camera): the episode's start time in its video file, and that file."""
        keys = [k for k, c in self.cameras.items() if c.stored_as == "video"]
        columns = ["episode_index"]
        for k in keys:
            columns += [f"videos/{k}/from_timestamp", f"videos/{k}/chunk_index", f"videos/{k}/file_index"]
        cols = self.meta.episodes.select_columns(columns).to_dict()
        offsets, paths = {}, {}
        for row, i in enumerate(cols["episode_index"]):
            for k in keys:
                offsets[(int(i), k)] = float(cols[f"videos/{k}/from_timestamp"][row])
                rel = self.meta.video_path.format(  # lerobot's own path template from info.json
                    video_key=k,
                    chunk_index=int(cols[f"videos/{k}/chunk_index"][row]),
                    file_index=int(cols[f"videos/{k}/file_index"][row]),
                )
                paths[(int(i), k)] = self.root / rel
        return offsets, paths

    def _read_data_paths(self) -> dict[int, Path]:
        """Per episode: the data file holding its rows, where image cameras' frames are (empty without one)."""
        if all(c.stored_as == "video" for c in self.cameras.values()):
            return {}
        cols = self.meta.episodes.select_columns(["episode_index", "data/chunk_index", "data/file_index"]).to_dict()
        return {
            int(i): self.root / self.meta.data_path.format(chunk_index=int(c), file_index=int(f))
            for i, c, f in zip(cols["episode_index"], cols["data/chunk_index"], cols["data/file_index"], strict=True)
        }

    def _read_timestamps(self) -> np.ndarray:
        files = sorted((self.root / "data").rglob("*.parquet"))
        if not files:
            raise PhrvlaError(f"dataset {self.root} has no data/*.parquet files; it is incomplete")
        try:
            table = pads.dataset([str(f) for f in files], format="parquet").to_table(columns=["index", "timestamp"])
        except (pa.ArrowException, OSError) as e:  # a file cut short or not parquet: say which
            bad = next((f for f in files if not _readable_parquet(f)), None)
            where = f"{bad.relative_to(self.root)} cannot be read" if bad else "its data files cannot be read"
            raise PhrvlaError(
                f"dataset {self.root} is damaged: {where} ({first_line(e)}); restore or re-download it"
            ) from e
        index = table.column("index").to_numpy()
        order = np.argsort(index, kind="stable")
        if not np.array_equal(index[order], np.arange(self.total_frames)):
            raise PhrvlaError(
                f"dataset {self.root} is inconsistent: frame `index` column is not 0..{self.total_frames - 1}"
            )
        return table.column("timestamp").to_numpy()[order].astype(np.float64)  # [N]

    def fingerprint(self) -> str:
        """sha256 of the dataset's info.json and its episode table (index, rows, tasks)."""
        info = _read_info(self.root)
        table = [[e.index, e.first, e.last, list(e.tasks)] for e in self.episodes]
        blob = json.dumps({"info": info, "episodes": table}, sort_keys=True).encode()
        return "sha256:" + hashlib.sha256(blob).hexdigest()

    def frames_digest(self, episode: int, cameras: list[str]) -> int:
        """A 64-bit digest of where an episode's frames are: for each camera its file (relative to the root), its
        start in that file, and a digest of the file's frame tables. For a video the sha256 of its `ftyp` and
        `moov` boxes (`mp4_header_sha`); for an image camera, of its column's chunk sizes in the data file
        (`DataFile.digest`). Frames re-encoded or re-recorded in place change it; a moved or copied dataset,
        and a video cut short past its header and restored, do not. 0 (cannot tell) when a video's header
        cannot be read whole."""
        h = hashlib.sha256()
        for cam in cameras:
            if self.cameras[cam].stored_as != "video":
                ep = self._by_index[episode]
                path = self._data_paths[episode]
                tables, start = self._data_file(path).digest(cam, ep.first, ep.last + 1), ep.first
            else:
                path = self._video_paths[(episode, cam)]
                if path not in self._headers:
                    self._headers[path] = mp4_header_sha(path)
                if self._headers[path] is None:
                    return 0
                tables, start = self._headers[path], self._video_offsets[(episode, cam)]
            h.update(json.dumps([path.relative_to(self.root).as_posix(), start, tables]).encode())
        return int.from_bytes(h.digest()[:8], "little") | 1

    def identity(self) -> dict:
        """JSON-serialisable identity of the dataset, as recorded in a target store."""
        return {
            "repo_id": self.repo_id,
            "root": str(self.root),
            "codebase_version": CODEBASE_VERSION,
            "fps": self.fps,
            "total_frames": self.total_frames,
            "total_episodes": len(self.episodes),
            "fingerprint": self.fingerprint(),
        }

    def check_frames(self, cameras: list[str]) -> None:
        """Decodes the first frame of each image camera: images phrvla cannot encode (16-bit, float) are refused
        before anything is computed, rather than failing every episode. A damaged image fails its episode only,
        when the run reaches it."""
        for cam in cameras:
            if self.cameras[cam].stored_as != "video":
                path = self._data_paths[self.episodes[0].index]
                if path.is_file() and cam not in pq.read_schema(path).names:  # was: every episode failing alone
                    raise PhrvlaError(
                        f"dataset {self.root}: meta/info.json declares camera '{cam}' as images in the data files, "
                        f"but {path.relative_to(self.root)} has no such column; fix its dtype in meta/info.json "
                        "(a video camera's is 'video')"
                    )
                try:
                    self.decode(self.episodes[0], cam, 0, 1)
                except UnsupportedImages:
                    raise
                except PhrvlaError:
                    pass

    def select_cameras(self, keys: list[str] | None) -> list[str]:
        """Checks requested camera keys (None means every camera, video or image) and returns them."""
        if keys is None:
            keys = list(self.cameras)
        if not keys:
            raise PhrvlaError(f"dataset {self.root} has no camera features")
        for key in keys:
            if not key:
                raise PhrvlaError(f"--cameras has an empty camera name; pass keys like {', '.join(self.cameras)}")
            if keys.count(key) > 1:
                raise PhrvlaError(f"--cameras names camera '{key}' twice; name each camera once")
            if key not in self.cameras:
                raise PhrvlaError(f"camera '{key}' is not in the dataset; its cameras are: {', '.join(self.cameras)}")
        return keys

    def episodes_of(self, indices: list[int]) -> list[Episode]:
        """The episodes numbered `indices`, in that order."""
        return [self._by_index[i] for i in indices]

    def select_episodes(self, spec: str | None) -> list[Episode]:
        """Episodes named by `spec` ("0-9,15,20-"; "-4" is 0-4; None or "all" means all), in row order."""
        if spec is None or spec.strip() == "all":
            return list(self.episodes)
        if not spec.strip():  # e.g. an unset shell variable: never silently every episode
            raise PhrvlaError("--episodes is empty; give a list like '0-9,15,20-', or leave it out for all episodes")
        by_index = {e.index: e for e in self.episodes}
        wanted: set[int] = set()
        beyond: list[str] = []  # what names episodes past the last one (never expanded: '0-999999999' is one item)
        last = max(by_index)
        for part in spec.split(","):
            part = part.strip()
            try:
                if not re.fullmatch(r"\d+|\d*\s*-\s*\d*", part):
                    raise ValueError(part)  # e.g. "1--2" or "-2-1" (no negative episode numbers), or ""
                if "-" in part:
                    a, b = (x.strip() for x in part.split("-", 1))
                    if not a and b:  # "-1" read as Python's last item would be another selection
                        log.warning(
                            "--episodes '%s' is the range 0-%s (for the last episode, give its number)", part, b
                        )
                    lo, hi = int(a) if a else 0, int(b) if b else last
                    if lo > hi and b:
                        raise PhrvlaError(f"--episodes '{spec}': range '{part}' is reversed; write it as '{hi}-{lo}'")
                    if lo > hi:
                        raise PhrvlaError(f"--episodes '{spec}': '{part}' starts after the last episode, {last}")
                    if hi > last:
                        first = max(lo, last + 1)
                        beyond.append(f"{first}-{hi}" if hi > first else str(hi))
                    wanted.update(range(lo, min(hi, last) + 1))
                elif int(part) > last:
                    beyond.append(part)
                else:
                    wanted.add(int(part))
            except ValueError:
                raise PhrvlaError(f"--episodes '{spec}' is not a list like '0-9,15,20-'") from None
        beyond = sorted(set(beyond), key=lambda x: int(x.split("-")[0]))  # "7,5,5" names 5 and 7
        missing = [*sorted(wanted - by_index.keys()), *beyond]  # gaps in the numbering, then past the last one
        if missing:
            raise PhrvlaError(f"--episodes names episodes {listed(missing)} that the dataset lacks (it has 0..{last})")
        return [e for e in self.episodes if e.index in wanted]

    def episode_files(self, episodes: list[int], cameras: list[str] | None = None) -> dict[int, list[Path]]:
        """The data file and video files of each of `episodes`; with `cameras`, the files those cameras' frames are
        read from only (their videos, and the data file where one of them is stored as images)."""
        wanted = set(episodes)
        # the data file: always, or with `cameras` where one of them is stored as images in it
        data = cameras is None or any(self.cameras[c].stored_as != "video" for c in cameras)
        cols = self.meta.episodes.select_columns(["episode_index", "data/chunk_index", "data/file_index"]).to_dict()
        files = {
            int(i): [self.root / self.meta.data_path.format(chunk_index=int(c), file_index=int(f))] if data else []
            for i, c, f in zip(cols["episode_index"], cols["data/chunk_index"], cols["data/file_index"], strict=True)
            if int(i) in wanted
        }
        for (e, cam), path in self._video_paths.items():
            if e in wanted and (cameras is None or cam in cameras):
                files[e].append(path)
        return files

    def missing_files(self, episodes: list[int]) -> list[Path]:
        """The data and video files of `episodes` that are not on disk (a `LeRobotDataset` would go to the hub
        for them)."""
        return sorted({p for files in self.episode_files(episodes).values() for p in files if not p.is_file()})

    def video_path(self, episode: Episode, camera: str) -> Path:
        return self._video_paths[(episode.index, camera)]

    def frames_file(self, episode: Episode, camera: str) -> Path:
        """The file holding a camera's frames of an episode: its video, or for an image camera the data file."""
        if self.cameras[camera].stored_as == "video":
            return self.video_path(episode, camera)
        return self._data_paths[episode.index]

    def timestamps(self, episode: Episode, camera: str, start: int, stop: int) -> list[float]:
        """Seconds into the camera's video file of frames `start..stop-1` of an episode."""
        offset = self._video_offsets[(episode.index, camera)]
        return (offset + self._timestamps[episode.first + start : episode.first + stop]).tolist()

    def decode(self, episode: Episode, camera: str, start: int, stop: int) -> torch.Tensor:
        """Decodes frames `start..stop-1` of an episode with lerobot's frame rule (thread-safe).

        The rule is `decode_video_frames_torchcodec`'s: lerobot's cached torchcodec decoder, the frame at
        index round(t * average_fps) for each timestamp t, the loaded frame closest to t, refused beyond
        the tolerance. Frames stay uint8: lerobot's per-frame loop and float conversion cost more than
        the decode itself, and `LeRobotDataset` items are exactly these frames / 255 (tested).

        An image camera's frames are its images in the data file, decoded by PIL (`phrvla.image_frames`).

        Returns:
            uint8 frames of shape (T, 3, H, W).
        """
        from lerobot.datasets.video_utils import FrameTimestampError

        if self.cameras[camera].stored_as != "video":
            path = self._data_paths[episode.index]
            blobs = self._data_file(path).images(camera, episode.first + start, episode.first + stop)
            return decode_images(blobs, f"camera '{camera}' in {path}")

        path = self.video_path(episode, camera)
        ts = self.timestamps(episode, camera, start, stop)
        decoder = self._decoder_cache().get_decoder(str(path))
        fps = decoder.metadata.average_fps
        batch = decoder.get_frames_at(indices=[round(t * fps) for t in ts])
        query, loaded = torch.tensor(ts), batch.pts_seconds.to(torch.float32)  # float32, as lerobot compares them
        dist, closest = (query[:, None] - loaded[None, :]).abs().min(1)
        if not bool((dist < TOLERANCE_S).all()):
            bad = int((dist >= TOLERANCE_S).nonzero()[0])
            raise FrameTimestampError(
                f"frame at {ts[bad]:.4f} s of {path} is {float(dist[bad]):.4f} s from the nearest decodable frame "
                f"(tolerance {TOLERANCE_S} s): the video and the timestamps disagree"
            )
        if torch.equal(closest, torch.arange(len(ts))):
            return batch.data  # (T, 3, H, W) uint8, the usual case: no copy
        return batch.data[closest]

    def __getstate__(self) -> dict:  # DataLoader workers get their own decoders
        state = self.__dict__.copy()
        for key in ("_local", "_caches", "_caches_lock"):
            del state[key]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local, self._caches, self._caches_lock = threading.local(), [], threading.Lock()

    def _decoder_cache(self):
        from lerobot.datasets.video_utils import VideoDecoderCache

        cache = getattr(self._local, "cache", None)
        if cache is None or self._local.pid != os.getpid():  # a forked worker must not reuse its parent's files
            cache = self._local.cache = VideoDecoderCache()
            self._local.pid = os.getpid()
            self._local.data_files = {}
            with self._caches_lock:
                self._caches += [cache, self._local.data_files]  # `close` clears both
        return cache

    def _data_file(self, path: Path) -> DataFile:
        """This thread's open `DataFile` of `path` (as decoders, one per thread and process)."""
        self._decoder_cache()
        files = self._local.data_files
        if path not in files:
            while len(files) >= OPEN_DATA_FILES:  # episodes come in row order: a few files open per thread
                del files[next(iter(files))]
            files[path] = DataFile(path)
        return files[path]

    def close(self) -> None:
        """Closes every thread's video decoders and data files (a later decode opens them again, and a later
        `close` closes those too: the threads' caches stay registered)."""
        with self._caches_lock:
            for cache in self._caches:
                cache.clear()
