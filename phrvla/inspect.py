"""Summaries of datasets, target stores and training runs, and `check_store`, the store-vs-dataset validator."""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from pathlib import Path

import numpy as np

from phrvla.dataset import LeRobotSource, recorded_elsewhere
from phrvla.errors import PhrvlaError, listed
from phrvla.paths import looks_local
from phrvla.store import ARRAYS, FRAMES_DIGEST, DamagedStoreError, TargetStore, being_read, being_written, damaged

log = logging.getLogger(__name__)
AGAINST = {"zero": "against zero dynamics", "mean": "against the mean latent"}  # an R²'s trivial predictor


def summarize_dataset(src: LeRobotSource) -> dict:
    """Episodes, frames, fps, cameras and tasks of a dataset."""
    tasks = Counter(t for e in src.episodes for t in e.tasks)
    return {
        "kind": "dataset",
        "repo_id": src.repo_id,
        "root": str(src.root),
        "robot_type": src.meta.robot_type,
        "episodes": len(src.episodes),
        "frames": src.total_frames,
        "fps": src.fps,
        "episode_length": {
            "min": min(e.length for e in src.episodes),
            "max": max(e.length for e in src.episodes),
            "mean": round(float(np.mean([e.length for e in src.episodes])), 1),
        },
        "cameras": {
            c.key: {"height": c.height, "width": c.width, "stored_as": c.stored_as, "codec": c.codec}
            for c in src.cameras.values()
        },
        "tasks": dict(tasks.most_common()),
    }


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def summarize_store(store: TargetStore) -> dict:
    """Encoder, cameras, shapes, dtype, bytes on disk, compression and coverage of a target store."""
    a = store.attrs
    complete = store.complete()
    filled = store.filled_rows(complete)
    itemsize = np.dtype(a["dtype"]).itemsize
    cameras, lost = {}, 0
    for cam in store.cameras:
        arrays = {}
        for name in ARRAYS:
            lost += len(store.lost_files(cam, name, filled))
            arr = store.array(cam, name)
            row_bytes = int(np.prod(arr.shape[1:])) * itemsize
            on_disk = _dir_bytes(store.path / cam / name)
            raw = int(filled.sum()) * row_bytes
            arrays[name] = {
                "shape": list(arr.shape),
                "chunks": list(arr.chunks),
                "shards": list(arr.shards) if arr.shards else None,
                "bytes_on_disk": on_disk,
                "bytes_raw": raw,
                "compression_ratio": round(raw / on_disk, 3) if on_disk else None,
            }
        cameras[cam] = arrays
    disk = sum(v["bytes_on_disk"] for c in cameras.values() for v in c.values())
    raw = sum(v["bytes_raw"] for c in cameras.values() for v in c.values())
    enc = a["encoder"]
    return {
        "kind": "store",
        "path": str(store.path),
        "format_version": a["format_version"],
        "phrvla_version": a.get("phrvla_version"),
        "created": a.get("created"),
        "dataset": a["dataset"],
        "encoder": enc,
        "dtype": a["dtype"],
        "layout": a["layout"],
        "num_frames": store.num_frames,
        "num_patches": a["num_patches"],
        "dim": a["dim"],
        "cameras": cameras,
        "coverage": {
            "episodes_complete": int(complete.sum()),
            "episodes_total": int(len(complete)),
            "frames_filled": int(filled.sum()),
            "frames_total": store.num_frames,
            "being_written": being_written(store.path),  # a phrvla-precompute holds its writer lock now
            "being_read": being_read(store.path),  # a phrvla-train holds its readers lock now
            "files_lost": lost,  # missing or cut files holding rows of complete episodes (`--check` names them)
        },
        "bytes_on_disk": _dir_bytes(store.path),  # the whole store, meta/ and metadata included
        "bytes_targets_on_disk": disk,  # the cameras' arrays: what `compression_ratio` divides by
        "bytes_raw": raw,
        "compression_ratio": round(raw / disk, 3) if disk else None,
    }


def _tolerance(dtype: np.dtype, *magnitudes: np.ndarray) -> np.ndarray:
    """Rounding slack of values recomputed from `dtype`-stored operands."""
    eps = float(np.finfo(dtype).eps)
    return 2 * eps * sum(np.abs(m) for m in magnitudes) + eps


def check_store(store: TargetStore, src: LeRobotSource, *, progress: bool = False) -> list[str]:
    """Validates a store against its dataset; returns the problems found (empty: the store is valid).

    Checks: fingerprint, frame count and episode rows; the delta mask; every complete episode's rows
    finite, `mean` equal to `patch` averaged over patches, deltas equal to `s[t+1] - s[t]` inside the
    episode and exactly 0 on its last frame (all within the storage dtype's rounding).
    """
    from tqdm import tqdm

    problems: list[str] = []
    a, fingerprint = store.attrs, src.fingerprint()
    same = a["dataset"]["fingerprint"] == fingerprint
    if not same:
        problems.append(f"dataset fingerprint differs: store has {a['dataset']['fingerprint']}, dataset {fingerprint}")
    if store.num_frames != src.total_frames:
        problems.append(f"frame count differs: store has {store.num_frames} rows, dataset {src.total_frames} frames")
        return problems
    store_eps = [(e.index, e.first, e.last) for e in store.episodes()]
    data_eps = [(e.index, e.first, e.last) for e in src.episodes]
    if store_eps != data_eps:
        problems.append("episode rows differ between store meta/ and the dataset's episode table")
        return problems
    for cam in store.cameras:
        if cam not in src.cameras:
            problems.append(f"camera {cam} of the store is not in the dataset")
    changed = store.changed_frames(src) if same else []  # another dataset's frames differ: reported above
    if changed:
        problems.append(
            f"episodes {listed(changed, 10)} were computed from other frames: their video or image files have "
            "changed since (re-encoded or re-recorded; then make the store again with phrvla-precompute --overwrite)"
            + recorded_elsewhere(a["dataset"], src.root)
        )
    expected_mask = np.ones(store.num_frames, dtype=bool)
    expected_mask[[e.last for e in src.episodes]] = False
    if not np.array_equal(store.read("meta", "delta_valid"), expected_mask):
        problems.append("meta/delta_valid does not mark exactly the last frame of every episode invalid")
    dtype = np.dtype(a["dtype"])
    flags = store.root["meta"]["complete"]
    if flags.nchunks_initialized < flags.nchunks:  # written at creation, so its file was deleted
        problems.append(
            "meta/complete has lost its chunk file: every episode reads as incomplete, complete ones included; "
            "re-run phrvla-precompute to recompute them"
        )
    digests = store.root["meta"][FRAMES_DIGEST] if store.records_frames else None
    if digests is not None and digests.nchunks_initialized < digests.nchunks:
        problems.append(
            f"meta/{FRAMES_DIGEST} has lost its chunk file: the frames of complete episodes can no longer be "
            "checked against the dataset; make the store again with phrvla-precompute --overwrite"
        )
    complete = store.complete()
    filled = store.filled_rows(complete)
    reported = {}  # (camera, array) -> (N,) bool: rows of files reported damaged, not checked episode by episode
    for cam in store.cameras:
        for name in ARRAYS:
            reported[cam, name] = np.zeros(store.num_frames, dtype=bool)
            lost = store.lost_files(cam, name, filled)
            for what in sorted(set(lost.values())):
                files = [k for k, w in lost.items() if w == what]
                one = len(files) == 1
                why = f", though {'it holds' if one else 'they hold'} rows of complete episodes" * (what == "missing")
                problems.append(_damaged_files(store, cam, name, files, f"{'is' if one else 'are'} {what}{why}"))
            for k in lost:
                reported[cam, name][_file_rows(store, cam, name, k)] = True
    work = [(e, cam) for e, ok in zip(src.episodes, complete, strict=True) if ok for cam in store.cameras]
    for ep, cam in tqdm(work, desc="check", unit="segment", disable=not progress):
        rows = slice(ep.first, ep.last + 1)
        where = f"episode {ep.index}, camera {cam}"
        v = {}
        for name in ARRAYS:
            if reported[cam, name][rows].any():  # its damage is said once per file, not once per episode
                continue
            try:
                v[name] = store.read(cam, name, rows).astype(np.float32)
            except DamagedStoreError as e:
                unreadable = _unreadable_files(store, cam, name, ep)
                for k, error in unreadable.items():
                    problems.append(_damaged_files(store, cam, name, [k], "is truncated or corrupt", error))
                    reported[cam, name][_file_rows(store, cam, name, k)] = True
                if not unreadable:  # each file reads alone: said of the episode
                    problems.append(f"{where}: {e}")
        if len(v) < len(ARRAYS):  # a damaged file: nothing to compare
            continue
        bad = [name for name in ARRAYS if not np.isfinite(v[name]).all()]
        if bad:
            problems.append(f"{where}: non-finite values in {', '.join(bad)}")
            continue
        p, m = v["patch"], v["mean"]  # (T, P, D), (T, D)
        if not (np.abs(p.mean(axis=1) - m) <= _tolerance(dtype, np.abs(p).mean(axis=1), m)).all():
            problems.append(f"{where}: mean is not patch averaged over patches")
        for name, s in (("delta_patch", p), ("delta_mean", m)):
            d = v[name]
            if np.any(d[-1] != 0):
                problems.append(f"{where}: {name} is not 0 on the episode's last frame")
            inner = s[1:] - s[:-1]
            if not (np.abs(inner - d[:-1]) <= _tolerance(dtype, s[1:], s[:-1], d[:-1])).all():
                problems.append(f"{where}: {name} is not s[t+1] - s[t]")
    return problems


def _file_rows(store: TargetStore, cam: str, name: str, k: int) -> slice:
    """The rows file k of `cam/name` holds."""
    n = store.file_rows(cam, name)
    return slice(k * n, min((k + 1) * n, store.num_frames))


def _damaged_files(store: TargetStore, cam: str, name: str, files: list[int], what: str, error=None) -> str:
    """The problem of files of `cam/name`, named with their rows: "... file c/1/0/0 (rows 8-15) is missing ..."."""
    named = []
    for k in files:
        rows = _file_rows(store, cam, name, k)
        named.append(f"{store.file_key(cam, name, k)} (rows {rows.start}-{rows.stop - 1})")
    plural = "s" if len(files) > 1 else ""
    return str(damaged(store.path, f"{cam}/{name} file{plural} {listed(named)} {what}", error))


def _unreadable_files(store: TargetStore, cam: str, name: str, ep) -> dict[int, BaseException | None]:
    """The files k of `cam/name` holding rows of episode `ep` that cannot be read, with zarr's error."""
    n = store.file_rows(cam, name)
    unreadable = {}
    for k in range(ep.first // n, ep.last // n + 1):
        try:
            store.read(cam, name, _file_rows(store, cam, name, k))
        except DamagedStoreError as e:
            unreadable[k] = e.__cause__
    return unreadable


def open_any(path: str, root: str | Path | None = None) -> TargetStore | LeRobotSource:
    """Opens PATH as a target store, a dataset directory, or a dataset repo id (at `root` when given)."""
    from phrvla.store import holds_store

    p = Path(path).expanduser()
    if holds_store(p):  # one whose root zarr.json was lost too: a damaged store
        return TargetStore.open(p, mode="r")
    if (p / "meta" / "info.json").is_file():
        return LeRobotSource(p.name, p)
    if p.exists():
        raise PhrvlaError(
            f"{path} is neither a phrvla target store, a LeRobot dataset directory nor a training run directory "
            "(with metrics.jsonl)"
        )
    if not looks_local(path) and not path.endswith(".zarr"):  # a store that is not there is no repo id either
        try:
            return LeRobotSource(path, root)
        except PhrvlaError as e:  # e.g. a mistyped runs/NAME: say that no such path exists first
            raise PhrvlaError(f"{path} is no path here, and as a dataset repo id: {e}") from e
    raise PhrvlaError(f"{path} does not exist; pass a target store, a dataset directory or a dataset repo id")


def is_run_dir(path: str | Path) -> bool:
    """True when `path` is a `phrvla-train` output directory (it holds metrics.jsonl)."""
    return (Path(path).expanduser() / "metrics.jsonl").is_file()


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The records of a run's metrics.jsonl, one per step, sorted by step.

    A resumed run may log a step twice (it re-runs the steps after its last checkpoint); the last
    record of a step wins.
    """
    path = Path(run_dir).expanduser() / "metrics.jsonl"
    try:
        data = path.read_bytes()
        lines = data.decode().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise PhrvlaError(f"cannot read {path}: {e}") from e
    by_step: dict[int, dict] = {}
    last = max((n for n, line in enumerate(lines, start=1) if line.strip()), default=0)
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None
            if n == last and not data.endswith(b"\n"):  # a crash cut the last write short
                why = "a crash, or the run is writing it now"
                log.warning("%s: its last line (%d) is cut short (%s); left out", path, n, why)
                continue
        if not isinstance(record, dict) or not isinstance(record.get("step"), int):
            raise PhrvlaError(f"{path} line {n} is not a JSON object with an integer 'step'; is it a phrvla-train log?")
        by_step[record["step"]] = record
    if not by_step:
        raise PhrvlaError(f"{path} is empty: the run has not logged a step yet")
    return [by_step[k] for k in sorted(by_step)]


def run_labels(paths: list[str]) -> list[str]:
    """Directory names of runs, or the paths as given where two names coincide."""
    names = [Path(p).expanduser().resolve().name for p in paths]
    return names if len(set(names)) == len(names) else [str(p) for p in paths]


def _last(records: list[dict], key: str) -> float | None:
    values = [r[key] for r in records if isinstance(r.get(key), int | float) and math.isfinite(r[key])]
    return values[-1] if values else None


def summarize_run(path: str | Path, label: str, records: list[dict]) -> dict:
    """Steps logged and the last losses and held-out R² of a training run, with what its last checkpoint says of
    the R²'s trivial predictor (`r2_against`: zero dynamics or the mean absolute latent) and `shuffle_targets`."""
    return {
        "path": str(path),
        "label": label,
        "steps_logged": len(records),
        "first_step": records[0]["step"],
        "last_step": records[-1]["step"],
        **{key: _last(records, key) for key in ("loss", "loss_vla", "loss_align", "heldout_r2")},
        **_run_setup(Path(path).expanduser()),
    }


def _run_setup(run_dir: Path) -> dict:
    """`r2_against` and `shuffle_targets` from the run's last checkpoint (None where it has none, or older)."""
    from phrvla.resume import PHR_STATE_DIR, RUN_SETTINGS, last_checkpoint

    setup = {"r2_against": None, "shuffle_targets": None}
    last = last_checkpoint(run_dir)
    if last is None:
        return setup
    try:
        config = json.loads((last / "training_state" / PHR_STATE_DIR / "config.json").read_text())
        if config.get("lambda_align"):  # a baseline (lambda = 0) has no head to score
            setup["r2_against"] = {"dynamics": "zero", "absolute": "mean"}.get(config.get("target_type"))
        settings = json.loads((last / "training_state" / RUN_SETTINGS).read_text())
        setup["shuffle_targets"] = settings.get("shuffle_targets")
    except (OSError, ValueError, AttributeError):  # a checkpoint without them, or cut short: left unsaid
        pass
    return setup


def format_summary(summary: dict) -> str:
    """Human-readable text of `summarize_dataset` or `summarize_store` output."""
    lines = []
    if summary["kind"] == "runs":
        for r in summary["runs"]:
            lines.append(
                f"training run {r['label']} at {r['path']}: {r['steps_logged']} steps logged "
                f"({r['first_step']}..{r['last_step']})"
            )
            values = ", ".join(f"{k} {_fmt(r[k])}" for k in ("loss", "loss_vla", "loss_align", "heldout_r2"))
            against = AGAINST.get(r.get("r2_against")) if r["heldout_r2"] is not None else None
            lines.append(f"  last {values}" + (f" ({against})" if against else ""))
            if r.get("shuffle_targets"):
                lines.append("  a control: --shuffle-targets (each sample trained on another sample's targets)")
        return "\n".join(lines)
    if summary["kind"] == "dataset":
        s = summary
        el = s["episode_length"]
        lines += [
            f"dataset {s['repo_id']} at {s['root']}",
            f"  episodes {s['episodes']}, frames {s['frames']}, fps {s['fps']}, "
            f"episode length {el['min']}..{el['max']} (mean {el['mean']})",
            "  cameras:",
        ]
        for key, c in s["cameras"].items():
            lines.append(f"    {key}: {c['width']}x{c['height']} (W x H) {c['stored_as']} {c['codec'] or ''}".rstrip())
        lines.append(f"  tasks ({len(s['tasks'])}):")
        lines += [f"    {n:4d} episodes: {t}" for t, n in s["tasks"].items()]
        return "\n".join(lines)
    s = summary
    e, cov = s["encoder"], s["coverage"]
    lines += [
        f"target store {s['path']} (format v{s['format_version']}, phrvla {s['phrvla_version']}, "
        f"created {s['created']})",
        f"  dataset {s['dataset']['repo_id']} at {s['dataset']['root']}"
        + ("" if Path(s["dataset"]["root"]).exists() else " (not there any more: pass --root with its new place)")
        + f", {s['num_frames']} frames, fingerprint {s['dataset']['fingerprint'][:23]}",
        f"  encoder {e['name']} {e['model_class']} from {e['checkpoint']} ({e['source']}), {e['num_parameters']:,} "
        f"parameters, weights {e['weights_sha256'][:23]}",
        f"    image {e['image_size'][1]}x{e['image_size'][0]} (W x H), patch "
        f"{e['patch_size']}, grid {e['patch_grid'][1]}x{e['patch_grid'][0]} = {e['num_patches']} patches, "
        f"dim {e['dim']}",
    ]
    if e.get("random_init"):
        lines.append("    WARNING: randomly initialised encoder (tests/demo): latents carry no pretrained meaning")
    lines += [
        f"  dtype {s['dtype']}, chunks of {s['layout']['chunk_rows']} frames, shards of {s['layout']['shard_rows']}",
        f"  coverage: {cov['episodes_complete']}/{cov['episodes_total']} episodes, "
        f"{cov['frames_filled']}/{cov['frames_total']} frames"
        + (" (a phrvla-precompute is writing to it now)" if cov.get("being_written") else "")
        + (" (a phrvla-train is reading it now)" if cov.get("being_read") else ""),
        *(
            [
                f"  WARNING: {cov['files_lost']} files holding rows of complete episodes are missing or cut short: "
                f"run phrvla-inspect {s['path']} --check"
            ]
            if cov.get("files_lost")
            else []
        ),  # fmt: skip
        f"  on disk {s['bytes_on_disk'] / 1e6:.2f} MB in all; targets {s['bytes_targets_on_disk'] / 1e6:.2f} MB, "
        f"raw {s['bytes_raw'] / 1e6:.2f} MB, compression {s['compression_ratio']}x",
        "  cameras:",
    ]
    for cam, arrays in s["cameras"].items():
        lines.append(f"    {cam}:")
        for name, v in arrays.items():
            lines.append(
                f"      {name:12s} {str(tuple(v['shape'])):18s} {v['bytes_on_disk'] / 1e6:8.2f} MB  "
                f"compression {v['compression_ratio']}x"
            )
    return "\n".join(lines)


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"
