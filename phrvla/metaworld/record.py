"""Records LeRobot v3.0 datasets from Meta-World's scripted expert policies (`phrvla-make-metaworld`).

Each frame holds what lerobot-eval gives a policy (`observation.image`: corner2, `observation.state`:
agent_pos) plus the gripperPOV view (`observation.images.gripper`, a target source only), the
4-dim action the expert took and lerobot's task description. Episode k of every task is reset with
seed `seed + k`; an episode ends at the first success or after `max_steps` steps. Failed episodes
are dropped unless `keep_failed`; every attempt is listed in `meta/phrvla_record.json`.

The dataset is recorded into `OUT.recording/` and renamed to `OUT` once finalized, so `OUT` exists only
as a whole dataset; an interrupted recording's `OUT.recording/` is removed by the next run into `OUT`.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from phrvla.dataset import drop_empty_image_dirs
from phrvla.errors import PhrvlaError
from phrvla.locks import beside, exclusive
from phrvla.metaworld import SIDECAR
from phrvla.metaworld.env import (
    GRIPPER_KEY,
    IMAGE_KEY,
    MAX_STEPS,
    RECORD_MIN_SIZE,
    STATE_KEY,
    MetaworldSim,
    check_image_size,
    check_max_steps,
    check_seed,
    make_env,
)
from phrvla.paths import writable_dir

log = logging.getLogger("phrvla.metaworld")
FPS = 80  # Meta-World's render_fps, as lerobot's metaworld env config


@dataclass
class RecordConfig:
    """What `phrvla-make-metaworld` records."""

    out: Path  # dataset directory to create (must not exist; recorded in `partial_dir(out)` first)
    repo_id: str  # the dataset's repo id, e.g. "local/metaworld-easy"
    tasks: tuple[str, ...]  # Meta-World task names, e.g. ("reach-v3",)
    num_episodes_per_task: int = 10  # attempts per task; kept <= this unless keep_failed
    seed: int = 0  # episode k of each task is reset with seed + k
    image_size: int = 128  # render size of both cameras (lerobot-eval: 480)
    max_steps: int = MAX_STEPS  # steps per attempt before it counts as failed
    keep_failed: bool = False  # keep unsuccessful attempts too (their success is False in the sidecar)
    progress: bool = True  # tqdm progress bar over attempts

    def __post_init__(self):
        self.out = Path(self.out)
        if not self.tasks:
            raise PhrvlaError("no tasks to record; give --tasks or --tier")
        if self.num_episodes_per_task < 1:
            raise PhrvlaError(f"--episodes-per-task {self.num_episodes_per_task}: record at least 1")
        check_image_size(self.image_size, RECORD_MIN_SIZE)
        check_max_steps(self.max_steps)
        check_seed(self.seed)
        _check_out_free(self.out)


def _check_out_free(out: Path) -> None:
    from phrvla.paths import enclosing_data

    if out.is_symlink() and not out.exists():  # was: recorded in full, then refused at the rename
        raise PhrvlaError(f"--out {out} is a link to {os.readlink(out)}, which does not exist; choose another path")
    if out.exists():
        raise PhrvlaError(f"--out {out} exists; choose a new directory or delete it")
    partial = partial_dir(out)
    if (partial.exists() or partial.is_symlink()) and not _is_recording(partial):  # was: deleted without a look
        raise PhrvlaError(
            f"{partial} exists and is no interrupted recording of {out} (no LeRobot meta/info.json in it); move it "
            "away, or choose another --out"
        )
    inside = enclosing_data(out)  # a dataset nested in another, or in a store, goes with it when that is remade
    if inside:
        raise PhrvlaError(f"--out {out} is inside {inside}; choose a directory outside it")


def _is_recording(partial: Path) -> bool:
    """A directory an interrupted recording left: LeRobot's metadata written first, or no file yet (its meta/
    directory may be made before info.json)."""
    if partial.is_symlink() or not partial.is_dir():
        return False
    return (partial / "meta" / "info.json").is_file() or not any(p.is_file() for p in partial.rglob("*"))


@dataclass
class Attempt:
    """One recorded attempt: its task, reset seed, length and success, and its dataset episode (or None)."""

    task: str
    seed: int
    num_steps: int
    success: bool
    episode_index: int | None = None


@dataclass
class RecordReport:
    """What a recording produced."""

    root: Path
    attempts: list[Attempt] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def num_kept(self) -> int:
        return sum(a.episode_index is not None for a in self.attempts)

    @property
    def num_dropped(self) -> int:
        return len(self.attempts) - self.num_kept

    @property
    def num_steps(self) -> int:
        return sum(a.num_steps for a in self.attempts)


def features(image_size: int) -> dict:
    """The dataset's features: two cameras, 4-dim state and action."""
    camera = {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    return {
        IMAGE_KEY: camera,
        GRIPPER_KEY: dict(camera),
        STATE_KEY: {"dtype": "float32", "shape": (4,), "names": ["hand_x", "hand_y", "hand_z", "gripper"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
    }


def rollout_expert(env: MetaworldSim, *, seed: int, max_steps: int, on_frame=None) -> tuple[int, bool]:
    """Runs the task's scripted expert from `reset(seed)`; calls `on_frame(frame)` for every step.

    Returns:
        (number of steps, success).
    """
    obs, _ = env.reset(seed=seed)
    for t in range(max_steps):
        action = np.clip(env.expert_policy.get_action(env.raw_obs), -1.0, 1.0).astype(np.float32)  # (4,)
        if on_frame is not None:
            on_frame(
                {
                    IMAGE_KEY: obs["pixels"],
                    GRIPPER_KEY: env.render_gripper(),
                    STATE_KEY: obs["agent_pos"].astype(np.float32),
                    "action": action,
                    "task": env.task_description,
                }
            )
        obs, _, terminated, truncated, info = env.step(action)
        if info["is_success"]:
            return t + 1, True
        if terminated or truncated:
            break
    return t + 1, False


def _drop_episode_buffer(ds) -> None:
    """Discards the buffered episode, its temporary video frames included (lerobot removes image keys only)."""
    index = ds.episode_buffer["episode_index"]
    ds.clear_episode_buffer()
    for key in ds.meta.video_keys:
        shutil.rmtree(ds._get_image_file_dir(index, key), ignore_errors=True)


def partial_dir(out: Path) -> Path:
    """Where the dataset of `out` is recorded until it is whole."""
    return out.with_name(out.name + ".recording")


def record(cfg: RecordConfig) -> RecordReport:
    """Records the dataset of `cfg`, one run per `cfg.out` at a time; raises `PhrvlaError` when no attempt
    succeeded."""
    writable_dir(cfg.out.parent, "--out's directory")
    busy = f"another phrvla-make-metaworld is recording {cfg.out} now; let it finish, or stop it first"
    with exclusive(beside(cfg.out, "recording"), busy):
        return _record(cfg)


def _record(cfg: RecordConfig) -> RecordReport:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    _check_out_free(cfg.out)  # again, under the lock: another run may have recorded it meanwhile
    partial = partial_dir(cfg.out)
    if partial.exists():  # no run holds the lock: a recording of ours that was cut short
        log.warning("removing %s, an interrupted recording of %s, and recording again", partial, cfg.out)
        shutil.rmtree(partial)
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")  # Meta-World's experts
    start = time.perf_counter()
    ds = LeRobotDataset.create(
        repo_id=cfg.repo_id, fps=FPS, features=features(cfg.image_size), root=partial, image_writer_threads=2
    )
    report = RecordReport(root=cfg.out)
    bar = tqdm(total=len(cfg.tasks) * cfg.num_episodes_per_task, desc="recording", disable=not cfg.progress)
    try:
        for task in cfg.tasks:
            env = make_env(task, image_size=cfg.image_size)
            try:
                for k in range(cfg.num_episodes_per_task):
                    seed = cfg.seed + k
                    num_steps, success = rollout_expert(env, seed=seed, max_steps=cfg.max_steps, on_frame=ds.add_frame)
                    attempt = Attempt(task, seed, num_steps, success)
                    if success or cfg.keep_failed:
                        attempt.episode_index = ds.meta.total_episodes
                        ds.save_episode()
                    else:
                        _drop_episode_buffer(ds)
                    report.attempts.append(attempt)
                    bar.update()
                    bar.set_postfix(kept=report.num_kept, dropped=report.num_dropped)
            finally:
                env.close()
    finally:
        bar.close()
        ds.finalize()
    report.seconds = time.perf_counter() - start
    if report.num_kept == 0:
        shutil.rmtree(partial)  # a dataset without episodes is of no use
        raise PhrvlaError(
            f"no successful demonstration in {len(report.attempts)} attempts (all dropped, nothing written); "
            "raise --max-steps, or pass --keep-failed to keep failed attempts"
        )
    sidecar = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items() if k != "progress"},
        "num_kept": report.num_kept,
        "num_dropped": report.num_dropped,
        "attempts": [asdict(a) for a in report.attempts],
    }
    (partial / SIDECAR).write_text(json.dumps(sidecar, indent=2) + "\n")
    drop_empty_image_dirs(partial)
    partial.rename(cfg.out)  # the dataset appears whole or not at all
    return report


def read_attempts(root: str | Path) -> list[dict]:
    """The per-attempt records (task, seed, num_steps, success, episode_index) of a recorded dataset."""
    path = Path(root) / SIDECAR
    if not path.is_file():
        raise PhrvlaError(f"{root} has no {SIDECAR}; it was not recorded by phrvla-make-metaworld")
    return json.loads(path.read_text())["attempts"]
