"""Stage two: fine-tune SmolVLA with the PHR future head on targets read from a store.

The trainer never imports or loads the frozen encoder: targets come from the store only.

    prepare(cfg)      store + dataset checks, policy, lerobot processors, loader, optimizer, scheduler
    train_step(...)   one optimisation step (forward, backward, clip, step), lerobot's update_policy
    save(run, step)   lerobot's checkpoint layout; pretrained_model/ is a plain SmolVLA

The policy a new run builds, and its checks, are `phrvla.policy_build`'s; what `--resume` reads and
checks is `phrvla.resume`'s.

Data-parallel through `accelerate`, as lerobot's own trainer does:
`accelerate launch --multi_gpu --num_processes W -m phrvla.cli.train ...` (W processes, on CPU too
with `--device cpu`), or `accelerate launch --cpu --num_processes W -m phrvla.cli.train ...`
(`phrvla.launch` starts the W processes accelerate's CPU launcher does not). `--batch-size` is per
process, the global batch is W times it. Each step's global batch, flow-matching noise and time
depend only on (seed, step), and each process takes its slice of them, so W processes compute the
same loss as one process with the global batch.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from phrvla.buffers import BUFFER, BufferPool, pooled_loader
from phrvla.dataset import fetching_missing, recorded_elsewhere, store_source, wrist_like
from phrvla.errors import PhrvlaError, check_device_present, first_line, listed, naming_out_of_memory, spans
from phrvla.locks import beside, exclusive
from phrvla.paths import enclosing_data, writable_dir
from phrvla.policy.export import to_smolvla
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK, PHRVLAPolicy
from phrvla.policy_build import build_policy, warn_if_untrained
from phrvla.resume import (
    PHR_STATE_DIR,
    RUN_SETTINGS,
    check_resumable,
    check_resumed_settings,
    last_checkpoint,
    policy_start,
    reading_checkpoint,
    resumed_policy,
    run_settings,
    stats_digest,
    store_identity,
)
from phrvla.store import TargetStore, reading
from phrvla.targets import PHRDataset, TargetReader, TargetSpec, collate

log = logging.getLogger(__name__)
MIXED_PRECISION = ("bf16", "no")  # accelerate's names; fp16 would need a loss scaler
SEED_LIMIT = 2**32  # seeds within +-2^32 keep seed * 1_000_003 + step (`step_noise`) an int64


@dataclass(frozen=True)
class TrainConfig:
    """Everything `phrvla-train` needs."""

    targets: Path  # the target store
    output_dir: Path  # checkpoints/ and metrics.jsonl go here
    vlm_path: str | None = None  # SmolVLM hub id or directory to build SmolVLA around, as lerobot does
    policy_path: str | None = None  # or: a pretrained SmolVLA (hub id or directory) to start from
    dataset: str | None = None  # repo id; None: the one recorded in the store (`dataset.store_source`)
    root: Path | None = None  # dataset directory; None: the one recorded in the store
    cameras: tuple[str, ...] | None = None  # target cameras; None: the store's first wrist-like one (or first)
    policy_cameras: tuple[str, ...] | None = None  # cameras the policy sees; None: every dataset camera
    granularity: str = "patch"
    target_type: str = "dynamics"
    lambda_align: float = 0.02
    horizon: int = 5
    stride: int = 1
    steps: int = 100
    batch_size: int = 8
    num_workers: int = 2
    device: str = "cpu"
    mixed_precision: str | None = None  # "bf16" or "no"; None: bf16 autocast on CUDA, none on CPU
    seed: int = 0
    save_every: int = 0  # checkpoint every N steps (0: only at the end)
    log_every: int = 1
    resume: bool = False
    holdout_episodes: int = 1  # last complete episodes kept out of training for the head's R² check
    eval_every: int = 0  # held-out R² every N steps (0: at the end only)
    shuffle_targets: bool = False  # control: train on other samples' targets
    policy_overrides: tuple[tuple[str, object], ...] = ()  # extra PHRVLAConfig fields (debug sizes in tests)
    progress: bool = True

    def __post_init__(self):
        for flag, value, low in (("--steps", self.steps, 1), ("--batch-size", self.batch_size, 1),
                                 ("--num-workers", self.num_workers, 0)):  # fmt: skip
            if value < low:
                raise PhrvlaError(f"{flag} must be {'positive' if low else 'at least 0'}, got {value}")
        if not 0 <= self.lambda_align < float("inf"):  # NaN included
            raise PhrvlaError(f"--lambda must be a finite number >= 0, got {self.lambda_align}")
        for flag, value in (("--save-every", self.save_every), ("--eval-every", self.eval_every),
                            ("--holdout-episodes", self.holdout_episodes)):  # fmt: skip
            if value < 0:
                raise PhrvlaError(f"{flag} must be >= 0, got {value}")
        if not -SEED_LIMIT <= self.seed < SEED_LIMIT:  # (seed, step) seed generators: was an overflow at step 1
            raise PhrvlaError(f"--seed must be in [-2^32, 2^32), got {self.seed}")
        if self.shuffle_targets and self.lambda_align == 0:
            raise PhrvlaError("--shuffle-targets is a control of the future head; it needs --lambda > 0")
        if (self.vlm_path is None) == (self.policy_path is None):
            raise PhrvlaError("pass exactly one of --policy-path (a pretrained SmolVLA) and --vlm-path (a SmolVLM)")
        check_device_present(self.device)
        if self.mixed_precision not in (None, *MIXED_PRECISION):
            raise PhrvlaError(f"--mixed-precision must be {' or '.join(MIXED_PRECISION)}, got '{self.mixed_precision}'")

    @property
    def precision(self) -> str:
        """The autocast the steps run under: the one asked for, else bf16 on CUDA and none on CPU."""
        return self.mixed_precision or ("bf16" if self.device.startswith("cuda") else "no")


@dataclass
class Run:
    cfg: TrainConfig
    accelerator: object  # accelerate.Accelerator
    policy: PHRVLAPolicy  # the module itself (checkpoints, evaluation)
    model: torch.nn.Module  # what the step calls: `policy`, wrapped for data parallelism when W > 1
    preprocessor: object
    postprocessor: object
    loader: torch.utils.data.DataLoader
    optimizer: torch.optim.Optimizer
    scheduler: object
    start_step: int
    heldout: torch.utils.data.DataLoader | None  # held-out episodes, for the head's R²
    target_mean: torch.Tensor  # (N, D) mean training target: the trivial predictor of the R²
    buffers: BufferPool | None = None  # the loader workers' recycled target buffers; `train_step` releases them
    record: dict = field(default_factory=dict)  # saved with each checkpoint (RUN_SETTINGS): what a resume repeats


class StepBatches(torch.utils.data.Sampler):
    """Batches of indices that depend only on (seed, step), so a resumed run sees the same batches.

    The global batch of a step has `batch_size * world` samples; process `rank` gets its slice.
    """

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        seed: int,
        start_step: int,
        num_steps: int,
        rank: int = 0,
        world: int = 1,
    ):
        self.n, self.bs, self.seed, self.start, self.stop = num_samples, batch_size, seed, start_step, num_steps
        self.rank, self.world = rank, world

    def __len__(self) -> int:
        return self.stop - self.start

    def __iter__(self):
        g = self.bs * self.world
        per_epoch = max(self.n // g, 1)
        for step in range(self.start, self.stop):
            epoch, k = divmod(step, per_epoch)
            perm = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 100_003 + epoch))
            batch = perm[k * g : (k + 1) * g] if self.n >= g else perm
            yield batch[self.rank * self.bs : (self.rank + 1) * self.bs].tolist()


def step_noise(
    seed: int, step: int, global_batch: int, chunk: int, action_dim: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flow-matching noise (G, chunk, A) and time (G,) of a step's global batch, from (seed, step) alone.

    The same distributions as SmolVLA's `sample_noise` / `sample_time`: standard normal noise, and
    t = 0.999 * Beta(1.5, 1) + 0.001, drawn by inverting the Beta(1.5, 1) CDF x^1.5.
    """
    gen = torch.Generator().manual_seed(seed * 1_000_003 + step)
    noise = torch.randn(global_batch, chunk, action_dim, generator=gen)
    u = torch.rand(global_batch, generator=gen)
    return noise, u.pow(1 / 1.5) * 0.999 + 0.001


def _check_store_matches_dataset(store: TargetStore, src) -> None:
    d = store.attrs["dataset"]
    if d["fingerprint"] != src.fingerprint() or store.num_frames != src.total_frames:
        raise PhrvlaError(
            f"target store {store.path} was computed from another dataset ({d['repo_id']}, {store.num_frames} frames, "
            f"{d['fingerprint'][:19]}) than {src.root} ({src.total_frames} frames, {src.fingerprint()[:19]}); "
            "precompute a store for this dataset"
        )
    changed = store.changed_frames(src)
    if changed:
        raise PhrvlaError(
            f"target store {store.path} holds the latents of other frames of episodes {listed(changed)}: their "
            f"video or image files in {src.root} have changed since (re-encoded or re-recorded; then make the store "
            f"again with phrvla-precompute --overwrite){recorded_elsewhere(d, src.root)}"
        )


def default_target_camera(cameras: list[str], warn: bool = True) -> str:
    """The paper's reference target camera: the first wrist-like key of the store, else its first camera (with a
    warning where there was a choice)."""
    wrist = [c for c in cameras if wrist_like(c)]
    choice = (wrist or cameras)[0]
    if warn and not wrist and len(cameras) > 1:
        log.warning("no wrist-like camera among the store's %s; targets from %s (--camera)", cameras, choice)
    return choice


def make_accelerator(device: str, mixed_precision: str):
    """lerobot's trainer settings: scheduler stepped by us, unused parameters allowed; `mixed_precision` is
    accelerate's ("bf16" or "no", `TrainConfig.precision`; an `accelerate launch --mixed_precision` flag does not
    override it)."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState
    from accelerate.utils import DistributedDataParallelKwargs

    if device.startswith("cuda:") and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise PhrvlaError(
            f"--device {device} names one GPU, but accelerate launch gives each process its own; pass --device cuda"
        )

    state = AcceleratorState._shared_state  # accelerate keeps one state per process, fixed by its first Accelerator
    if state:
        fixed = {"mixed precision": state.get("_mixed_precision"), "device": getattr(state.get("device"), "type", None)}
        for what, wanted in (("mixed precision", mixed_precision), ("device", torch.device(device).type)):
            if fixed[what] not in (None, wanted):
                raise PhrvlaError(
                    f"{what} '{wanted}' asked for, but an earlier training in this process set accelerate to "
                    f"'{fixed[what]}', which accelerate fixes per process; run this training in its own process"
                )
    if device.startswith("cuda:"):  # one GPU of several: the current one, which "cuda" means from here on
        torch.cuda.set_device(torch.device(device))
    try:
        accelerator = Accelerator(
            cpu=device == "cpu",
            mixed_precision=mixed_precision,
            step_scheduler_with_optimizer=False,
            kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        )
    except ValueError as e:  # e.g. "bf16 mixed precision requires ... a supported device"
        if f"{mixed_precision} mixed precision" not in str(e):
            raise
        raise PhrvlaError(
            f"mixed precision '{mixed_precision}' is not available here ({str(e).splitlines()[0]}); "
            "pass --mixed-precision no"
        ) from e
    if accelerator.gradient_accumulation_steps != 1:  # read from the environment, e.g. a launcher's flag
        raise PhrvlaError(
            f"accelerate asks for gradient accumulation over {accelerator.gradient_accumulation_steps} steps "
            "(ACCELERATE_GRADIENT_ACCUMULATION_STEPS or accelerate launch --gradient_accumulation_steps), which "
            "phrvla-train does not do (it would only scale the loss): unset it, and raise --batch-size or the "
            "process count for a larger batch"
        )
    return accelerator


def prepare(cfg: TrainConfig) -> Run:
    """Checks the store against the dataset and builds everything a run needs (or resumes one)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    accelerator = make_accelerator(cfg.device, cfg.precision)
    torch.backends.cudnn.benchmark = True  # as lerobot_train sets them (CUDA only: no effect on CPU numerics)
    torch.backends.cuda.matmul.allow_tf32 = True
    if not accelerator.is_main_process:  # one process reports
        logging.getLogger("phrvla").setLevel(logging.WARNING)
    _check_output_dir(cfg)
    store = TargetStore.open(cfg.targets)
    src = store_source(store.attrs["dataset"], cfg.dataset, cfg.root)
    _check_store_matches_dataset(store, src)
    checkpoint = last_checkpoint(cfg.output_dir) if cfg.resume else None
    if cfg.resume and checkpoint is None:
        raise PhrvlaError(f"--resume: no checkpoint in {cfg.output_dir}/checkpoints; start without --resume")
    resumed = saved_config = None  # the checkpoint's RUN_SETTINGS, and its policy's config as saved
    if checkpoint is not None:
        with reading_checkpoint(checkpoint):
            resumed = check_resumable(cfg, accelerator, checkpoint / "training_state", store)
            saved_config = json.loads((checkpoint / "training_state" / PHR_STATE_DIR / "config.json").read_text())
    cameras = cfg.cameras
    if cameras is None and checkpoint is not None:  # the run's own cameras (the default was another before session 7)
        cameras = tuple(saved_config["target_cameras"])
    elif cameras is None:
        cameras = (default_target_camera(store.cameras),)
    episodes = _complete_episodes(store, accelerator)  # before the reader: its own snapshot holds all of them
    reader = TargetReader(store, TargetSpec(cameras, cfg.granularity, cfg.target_type, cfg.horizon, cfg.stride))
    torch.manual_seed(cfg.seed)
    if checkpoint is not None:
        policy = resumed_policy(checkpoint, saved_config["vlm_model_name"])
        check_resumed_settings(cfg, policy.config, saved_config, cameras)
    else:
        policy = build_policy(cfg, store, src.meta, cameras)
    warn_if_untrained(store, policy.config.vlm_model_name)
    # where lerobot's preprocessor puts batches: this run's device (a resumed config holds the one it started on),
    # as its type, as lerobot_train passes it ("cuda": the GPU accelerate made current for this process)
    policy.config.device = accelerator.device.type
    policy.to(accelerator.device)
    _check_stats(policy.config, src)
    train_eps, held_eps = _split_episodes(cfg, store, episodes, resumed)
    num_held = len(held_eps)
    delta_timestamps = resolve_delta_timestamps(policy.config, src.meta)
    gone = src.missing_files(train_eps + held_eps)
    more = f" (and {len(gone) - 1} more)" if len(gone) > 1 else ""
    incomplete = (
        f"dataset {src.root} is incomplete: {gone[0].relative_to(src.root)}{more} is missing; restore it from the "
        "dataset's source, or download the dataset again"
        if gone
        else ""
    )
    with fetching_missing(incomplete, src.repo_id):  # was: lerobot's hub download and its traceback, no file named
        dataset = LeRobotDataset(src.repo_id, root=src.root, episodes=train_eps, delta_timestamps=delta_timestamps)
    global_batch = cfg.batch_size * accelerator.num_processes
    if len(dataset) < global_batch:  # a step's batch could not be filled (the sampler never repeats a frame in one)
        raise PhrvlaError(
            f"the training episodes hold {len(dataset)} frames, fewer than the global batch of {global_batch} "
            f"(--batch-size {cfg.batch_size} x {accelerator.num_processes} processes); lower --batch-size"
            + (f" or lower --holdout-episodes (now {num_held})" if num_held else "")
        )
    heldout = None
    if cfg.eval_every and accelerator.is_main_process and (cfg.lambda_align == 0 or not held_eps):
        why = "--lambda 0 trains no future head" if cfg.lambda_align == 0 else "this run holds no episode out"
        log.warning("--eval-every %d: %s, so there is no R² to report", cfg.eval_every, why)
    if _has_target_steps(cfg, store, train_eps, held_eps):  # and refuses training samples that have none
        held = LeRobotDataset(src.repo_id, root=src.root, episodes=held_eps, delta_timestamps=delta_timestamps)
        heldout = torch.utils.data.DataLoader(
            PHRDataset(held, reader), batch_size=cfg.batch_size, num_workers=0, collate_fn=collate
        )
    src.close()
    stats = stats_digest(src.meta.stats)  # not in the dataset's fingerprint: a recomputed meta/stats.json
    if resumed is not None and resumed.get("stats") not in (None, stats):  # recorded since session 13
        raise PhrvlaError(
            f"--resume: the dataset's normalisation stats ({src.root / 'meta' / 'stats.json'}) are not those the "
            "checkpoint was trained with; the resumed run would normalise its states and actions otherwise: restore "
            "them, or start a new --output-dir"
        )
    pre, post = make_smolvla_pre_post_processors(policy.config, dataset_stats=src.meta.stats)
    optimizer = build_optimizer(policy, cfg.device)
    # lerobot's cosine schedule scales its warm-up and decay to the run's length: a resume keeps the length the run
    # started with, so its learning rates are the uninterrupted run's, whatever --steps it gives
    schedule_steps = (resumed or {}).get("schedule_steps", cfg.steps)
    if min(schedule_steps, cfg.steps) >= policy.config.scheduler_decay_steps:  # neither is rescaled: the same curve
        schedule_steps = cfg.steps
    if schedule_steps != cfg.steps:
        log.warning(
            "--steps %d: the learning-rate schedule stays the %d steps this run started with%s",
            cfg.steps, schedule_steps,
            f" (from step {schedule_steps} on, its final learning rate)" if cfg.steps > schedule_steps else "",
        )  # fmt: skip
    scheduler = policy.config.get_scheduler_preset().build(optimizer, schedule_steps)
    start = 0
    if checkpoint is not None:
        from lerobot.utils.train_utils import load_training_state

        with reading_checkpoint(checkpoint):
            _take_saved_kernel_flags(optimizer, checkpoint)
            start, optimizer, scheduler = load_training_state(checkpoint, optimizer, scheduler)
        _fused_on_cpu(optimizer, cfg.device)  # the saved groups replaced the built ones
    with_head = policy.future_head is not None  # lambda = 0: plain SmolVLA training, no targets read
    samples = dataset  # lerobot's samples; with the head, joined with their targets
    if with_head:
        shuffle_seed = cfg.seed + 1 if cfg.shuffle_targets else None
        samples = PHRDataset(dataset, reader, shuffle_seed=shuffle_seed)
    loader, buffers = pooled_loader(  # with the head and workers: targets in recycled buffers, released by train_step
        samples,
        reader.batch_specs(cfg.batch_size) if with_head else None,
        batch_sampler=StepBatches(
            len(dataset),
            cfg.batch_size,
            cfg.seed,
            start,
            cfg.steps,
            accelerator.process_index,
            accelerator.num_processes,
        ),
        num_workers=cfg.num_workers,
        generator=torch.Generator().manual_seed(cfg.seed),  # the global RNG stays the model's alone
        pin_memory=cfg.device.startswith("cuda"),
        collate_fn=collate,
    )
    what = (
        f"targets {'+'.join(cameras)} of {cfg.target_type}, {cfg.granularity}, horizon {cfg.horizon} x stride "
        f"{cfg.stride}: {reader.bytes_per_sample() / 1e3:.1f} kB of targets per sample from the store"
        + (
            " (--shuffle-targets: a control, each sample paired with another sample's targets)"
            if cfg.shuffle_targets
            else ""
        )
        if with_head
        else "lambda = 0: plain SmolVLA training, no future head, no targets read"
    )
    log.info(
        "%s; global batch %d = %d x %d processes; mixed precision: %s",
        what, cfg.batch_size * accelerator.num_processes, cfg.batch_size, accelerator.num_processes,
        accelerator.mixed_precision,
    )  # fmt: skip
    log.info("%s", _episodes_line(store, episodes, train_eps, held_eps, len(dataset)))
    if checkpoint is not None:  # (was: nothing said so, unless the schedule's warning came)
        log.info("resuming from %s at step %d of %d", checkpoint, start, cfg.steps)
    target_mean = torch.zeros(reader.shape[1:])
    if heldout is not None and with_head:
        target_mean = _mean_target(dataset, reader)
    model, optimizer = accelerator.prepare(policy, optimizer)
    record = {**run_settings(cfg, accelerator), "train_episodes": train_eps, "heldout_episodes": held_eps}
    record["store"] = store_identity(store)
    record["start"] = policy_start(cfg)
    record["schedule_steps"] = schedule_steps
    record["stats"] = stats
    return Run(
        cfg, accelerator, policy, model, pre, post, loader, optimizer, scheduler, start, heldout, target_mean, buffers,
        record,
    )  # fmt: skip


def _complete_episodes(store: TargetStore, accelerator) -> list[int]:
    """The episodes complete in the store, as the main process reads them once: every process trains on the same
    ones while a phrvla-precompute resume may complete more (completion only grows: `--overwrite` waits for the
    run, `store.reading`)."""
    from accelerate.utils import broadcast_object_list

    episodes = None
    if accelerator.is_main_process:
        episodes = [e.index for e, ok in zip(store.episodes(), store.complete(), strict=True) if ok]
    if accelerator.num_processes > 1:
        episodes = broadcast_object_list([episodes], from_process=0)[0]
    if not episodes:
        flags = store.root["meta"]["complete"]
        if flags.nchunks_initialized < flags.nchunks:  # written when the store is made: its file was lost since
            raise PhrvlaError(
                f"target store {store.path}: meta/complete has lost its chunk file, so every episode reads as "
                "incomplete; re-run phrvla-precompute on it to recompute them"
            )
        raise PhrvlaError(
            f"target store {store.path} has no complete episode yet; run (or finish) phrvla-precompute on it first"
        )
    return episodes


def _check_stats(config, src) -> None:
    """Says when the dataset lacks stats SmolVLA normalises with (lerobot's normalizer passes a feature without
    stats through as it is: a run on unnormalised states and actions, without a word)."""
    from lerobot.configs.types import NormalizationMode

    features = {**config.input_features, **config.output_features}
    normalised = [
        k for k, f in features.items()
        if config.normalization_mapping.get(f.type.value, NormalizationMode.IDENTITY) != NormalizationMode.IDENTITY
    ]  # fmt: skip
    stats = src.meta.stats or {}
    keys = {NormalizationMode.MEAN_STD: ("mean", "std"), NormalizationMode.MIN_MAX: ("min", "max")}
    for k in normalised:  # was: a shape RuntimeError at step 1, or a NaN loss blamed on the targets
        mode = config.normalization_mapping.get(features[k].type.value)
        for name in keys.get(mode, ()) if stats.get(k) else ():
            value = np.asarray(stats[k].get(name, np.nan), dtype=np.float64)
            if value.shape != tuple(features[k].shape) or not np.isfinite(value).all():
                what = f"has shape {list(value.shape)}" if value.shape != tuple(features[k].shape) else "is not finite"
                raise PhrvlaError(
                    f"dataset {src.root}: meta/stats.json's {k} {name} {what}, for a feature of shape "
                    f"{list(features[k].shape)}; recompute the stats (lerobot.datasets.compute_stats)"
                )
    lacking = [k for k in normalised if not stats.get(k)]
    if lacking:  # as lerobot-train would run it; said, not refused
        log.warning(
            "dataset %s has no normalisation stats for %s (meta/stats.json): SmolVLA trains on them unnormalised, "
            "as lerobot-train would; restore meta/stats.json, or recompute it (lerobot.datasets.compute_stats), "
            "for the normalised run", src.root, ", ".join(lacking)
        )  # fmt: skip


def _check_output_dir(cfg: TrainConfig) -> None:
    """A new run never writes into another run's directory: its checkpoints and metrics would mix."""
    out = cfg.output_dir
    inside = enclosing_data(out, itself=True)
    if inside:  # a re-run of phrvla-precompute --overwrite, or a re-recorded dataset, would delete the run
        raise PhrvlaError(f"--output-dir {out} is inside {inside}; choose a directory outside it")
    writable_dir(out, "--output-dir", create=False)  # before the run is built, not after it
    ckpts = out / "checkpoints"
    steps = sorted((p.name for p in ckpts.iterdir() if p.name.isdigit()), key=int) if ckpts.is_dir() else []
    complete = [s for s in steps if (ckpts / s / "training_state" / RUN_SETTINGS).is_file()]  # written last
    link = ckpts / "last"
    if link.is_dir() and not link.is_symlink():  # a copy that followed links (cp -rL, rsync -L): was trained on,
        to = f"ln -s {complete[-1]} {link}" if complete else "--resume from a checkpoint's copy"  # then a traceback
        raise PhrvlaError(
            f"{link} is a directory, not the link to a checkpoint that lerobot and phrvla keep there (copied with "
            f"links followed?); replace it by the link: rm -r {link} && {to}"
        )
    if complete and not link.exists():  # removed or dangling by hand: never read as "no checkpoint" (and started over)
        what = f"points to {os.readlink(link)}, which does not exist" if link.is_symlink() else "is missing"
        raise PhrvlaError(
            f"{link} {what}, but {ckpts} holds complete checkpoints {', '.join(complete)}; point it at the one to "
            f"continue from (ln -sfn {complete[-1]} {link}) and pass --resume, or choose a new --output-dir"
        )
    if not cfg.resume and last_checkpoint(out) is not None:
        raise PhrvlaError(
            f"--output-dir {out} already holds a run (checkpoints {', '.join(steps)}); pass --resume to continue "
            "it, or choose a new --output-dir"
        )
    if not cfg.resume and steps:  # lerobot links checkpoints/last once a save is complete: the first one was cut
        log.warning("%s holds %s but no checkpoints/last (a first save was interrupted); starting over", ckpts, steps)


def _open_metrics(path: Path, start: int):
    """`metrics.jsonl` opened for appending the steps after `start`. A resumed run keeps the lines of steps up
    to its checkpoint and drops later ones (logged before an interruption, run again now) and lines cut by a
    crash; a new run replaces the log of an earlier one that saved no checkpoint."""
    kept = []
    if path.is_file() and start > 0:
        for line in path.read_text().splitlines():
            try:
                m = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(m, dict) and isinstance(m.get("step"), int) and m["step"] <= start:
                kept.append(line + "\n")
    elif path.is_file() and path.stat().st_size:
        log.warning("%s of an earlier run that saved no checkpoint is replaced", path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    tmp.replace(path)
    return path.open("a")


@contextmanager
def _metrics_log(path: Path, start: int) -> Iterator:
    """`_open_metrics`, closed on the way out; after an error (e.g. a write that found the disk full) a close that
    fails again to flush what is buffered does not replace that error's one line with its traceback."""
    f = _open_metrics(path, start)
    try:
        yield f
    except BaseException:
        try:
            f.close()
        except OSError:
            pass
        raise
    f.close()


def _split_episodes(
    cfg: TrainConfig, store: TargetStore, episodes: list[int], saved: dict | None
) -> tuple[list[int], list[int]]:
    """(training, held-out) episodes: the last `--holdout-episodes` complete ones are held out; a resumed run
    keeps its own, however many episodes a phrvla-precompute resume has completed since."""
    if saved is not None:
        train_eps, held_eps = saved["train_episodes"], saved["heldout_episodes"]
        missing = sorted(set(train_eps + held_eps) - set(episodes))
        if missing:
            raise PhrvlaError(
                f"--resume: the checkpoint trained on episodes {listed(missing)}, which are not complete in "
                f"{store.path} now; resume with the "
                "store it trained on, or start a new --output-dir"
            )
        return train_eps, held_eps
    num_held = cfg.holdout_episodes if len(episodes) > cfg.holdout_episodes else 0
    if cfg.holdout_episodes and not num_held:
        log.warning(
            "no held-out R² of the head: --holdout-episodes %d would leave none of the %d complete episodes to train "
            "on, so all of them train",
            cfg.holdout_episodes, len(episodes),
        )  # fmt: skip
    return episodes[: len(episodes) - num_held], episodes[len(episodes) - num_held :]


def _episodes_line(
    store: TargetStore, complete: list[int], train_eps: list[int], held_eps: list[int], frames: int
) -> str:
    """The episodes a run trains on and holds out, and the dataset's others: not (yet) precomputed, or complete in
    the store but not used by a resumed run (it keeps its own split)."""
    line = f"episodes {spans(train_eps)} train ({frames} frames), {spans(held_eps)} held out"
    every = [e.index for e in store.episodes()]
    missing = sorted(set(every) - set(complete))  # from the run's own snapshot of the flags
    if missing:
        line += f"; episodes {spans(missing)} (of the dataset's {len(every)}) are not complete in {store.path}, unused"
    unused = sorted(set(complete) - set(train_eps) - set(held_eps))
    if unused:
        line += f"; {spans(unused)} complete in the store but not in this resumed run (a new --output-dir uses them)"
    return line


def _has_target_steps(cfg: TrainConfig, store: TargetStore, train_eps: list[int], held_eps: list[int]) -> bool:
    """Refuses a run whose training samples have no target step inside their episode (the head would learn
    nothing: every step masked); False, with a warning, when the held-out ones have none (no R² to report)."""
    if cfg.lambda_align == 0:  # no head: nothing to score
        return False
    length = {e.index: e.length for e in store.episodes()}
    longest = max(length[e] for e in train_eps)  # step k of frame t is inside its episode when t + k·S <= last
    if longest <= cfg.stride:
        raise PhrvlaError(
            f"no training sample has a target step inside its episode: the longest training episode has {longest} "
            f"frame(s), and --stride {cfg.stride} needs at least {cfg.stride + 1}; lower --stride, or train on "
            "longer episodes"
        )
    held = max((length[e] for e in held_eps), default=0)
    if held_eps and held <= cfg.stride:
        log.warning(
            "no held-out R² of the head: the held-out episodes %s have at most %d frame(s), no target step inside "
            "them at --stride %d; they stay out of training (a new run with more --holdout-episodes scores longer "
            "ones)",
            listed(held_eps), held, cfg.stride,
        )  # fmt: skip
        return False
    return bool(held_eps)


def _mean_target(dataset, reader: TargetReader, max_samples: int = 512) -> torch.Tensor:
    """(N, D) mean of the valid training targets (over at most `max_samples` evenly spaced samples)."""
    import numpy as np

    rows = np.asarray(dataset.hf_dataset["index"]).flatten()
    rows = rows[np.linspace(0, len(rows) - 1, min(max_samples, len(rows))).astype(int)]
    total, count = torch.zeros(reader.shape[1:]), 0
    for row in rows:
        target, mask = reader(int(row))
        total += target[mask].float().sum(dim=0)
        count += int(mask.sum())
    return total / max(count, 1)


def _split_targets(run: Run, batch: dict) -> tuple[dict, dict]:
    targets = {k: batch.pop(k) for k in (TARGET, TARGET_MASK) if k in batch}  # lerobot's processors drop them
    batch = run.preprocessor(batch)
    # non-blocking only from pinned memory: a pooled buffer may be refilled once the step has released it
    targets = {k: v.to(run.accelerator.device, non_blocking=v.is_pinned()) for k, v in targets.items()}
    if TARGET in targets:
        targets[TARGET] = targets[TARGET].float()  # stored as float16; the loss is taken in float32
    return batch, targets


@torch.no_grad()
def heldout_r2(run: Run) -> dict:
    """R² of the future head on the held-out episodes, against trivial predictors.

    `heldout_r2` uses the issue's trivial predictor: zero for dynamics (no change), the mean
    training target for absolute latents. `heldout_r2_vs_zero` and `heldout_r2_vs_mean` give both.
    Flow-matching noise and time are fixed (seeded noise, t = 0.5), so the number is reproducible.
    """
    policy, cfg = run.policy, run.cfg
    if run.heldout is None or policy.future_head is None:
        return {}
    policy.eval()
    gen = torch.Generator().manual_seed(cfg.seed)
    mean = run.target_mean.to(run.accelerator.device)
    sse = sse_mean = sse_zero = 0.0
    steps = 0  # valid (sample, horizon step) pairs the figures rest on
    for raw in run.heldout:  # episodes with a target step inside them (`_has_target_steps`): no 0 / 0 below
        batch, t = _split_targets(run, raw)
        b = t[TARGET].shape[0]
        steps += int(t[TARGET_MASK].sum())
        noise = torch.randn(b, policy.config.chunk_size, policy.config.max_action_dim, generator=gen).to(
            run.accelerator.device
        )
        pred = policy.predict_future(batch, noise=noise, time=torch.full((b,), 0.5, device=run.accelerator.device))
        sse, sse_mean, sse_zero = (
            acc + part
            for acc, part in zip(
                (sse, sse_mean, sse_zero), squared_errors(pred, t[TARGET], t[TARGET_MASK], mean), strict=True
            )
        )
    vs_zero, vs_mean = 1 - sse / max(sse_zero, 1e-12), 1 - sse / max(sse_mean, 1e-12)
    main = vs_zero if policy.config.target_type == "dynamics" else vs_mean
    return {"heldout_r2": main, "heldout_r2_vs_zero": vs_zero, "heldout_r2_vs_mean": vs_mean, "heldout_steps": steps}


def squared_errors(pred, target, mask, mean) -> tuple[float, float, float]:
    """Sums over valid steps of (pred - y)^2, (mean - y)^2 and y^2; pred/target (B, H, N, D), mask (B, H)."""
    y = target[mask]  # (V, N, D)
    return float((pred[mask] - y).pow(2).sum()), float((y - mean).pow(2).sum()), float(y.pow(2).sum())


def build_optimizer(policy, device: str) -> torch.optim.Optimizer:
    """lerobot's SmolVLA optimizer preset (AdamW, its lr, betas, eps and weight decay). On CPU its fused kernel:
    the same update, where AdamW's CPU default loops over the parameter tensors in Python, about a dozen
    small ops each (a third of a tiny policy's optimizer step)."""
    return _fused_on_cpu(policy.config.get_optimizer_preset().build(policy.get_optim_params()), device)


def _fused_on_cpu(optimizer: torch.optim.Optimizer, device: str) -> torch.optim.Optimizer:
    if device == "cpu" and type(optimizer) is torch.optim.AdamW:
        for group in optimizer.param_groups:  # what AdamW(..., fused=True) sets; kept in checkpoints
            group["fused"] = True
    return optimizer


def _take_saved_kernel_flags(optimizer: torch.optim.Optimizer, checkpoint: Path) -> None:
    """Gives the built param groups the checkpoint's `fused`/`foreach` flags: lerobot's loader refuses saved
    hyperparameters whose types differ from the built ones (None vs True), e.g. a checkpoint written on another
    device, or by a phrvla before the fused kernel."""
    from lerobot.utils.constants import OPTIMIZER_PARAM_GROUPS

    saved = json.loads((checkpoint / "training_state" / OPTIMIZER_PARAM_GROUPS).read_text())
    for group, old in zip(optimizer.param_groups, saved, strict=False):
        for flag in ("fused", "foreach"):
            if flag in old and flag in group:
                group[flag] = old[flag]


def train_step(run: Run, batch: dict, step: int) -> dict:
    """Optimisation step `step` (1-based) on a raw batch; returns its metrics (averaged over processes).

    Releases the batch's recycled target buffers when it is done: do not read the batch after the step."""
    acc, config, cfg = run.accelerator, run.policy.config, run.cfg
    pooled = batch.pop(BUFFER, None)
    batch, targets = _split_targets(run, batch)
    batch.update(targets)
    world, rank, b = acc.num_processes, acc.process_index, cfg.batch_size
    noise, time = step_noise(cfg.seed, step, b * world, config.chunk_size, config.max_action_dim)
    noise, time = (x[rank * b : (rank + 1) * b].to(acc.device) for x in (noise, time))  # this process's slice
    denominator = None
    if world > 1 and TARGET_MASK in batch:  # valid steps of the global batch, shared out over the processes
        denominator = acc.reduce(batch[TARGET_MASK].sum().float(), "sum").clamp(min=1.0) / world
    run.model.train()
    with acc.autocast():
        loss, info = run.model(batch, noise=noise, time=time, align_denominator=denominator)
    run.optimizer.zero_grad(set_to_none=True)
    acc.backward(loss)
    if config.optimizer_grad_clip_norm > 0:
        grad_norm = acc.clip_grad_norm_(run.model.parameters(), config.optimizer_grad_clip_norm)
    else:  # as lerobot's update_policy: 0 means no clipping, the norm is only measured
        grad_norm = torch.nn.utils.clip_grad_norm_(run.model.parameters(), float("inf"), error_if_nonfinite=False)
    run.optimizer.step()
    if run.scheduler is not None:
        run.scheduler.step()
    del batch, targets
    if pooled is not None:
        run.buffers.release(pooled)  # nothing reads the batch's targets any more
    parts = torch.tensor([info["loss"], info["loss_vla"], info["loss_align"]], device=acc.device)
    loss, loss_vla, loss_align = (float(x) for x in (acc.reduce(parts, "mean") if world > 1 else parts))
    return {
        "loss": loss,
        "loss_vla": loss_vla,
        "loss_align": loss_align,
        "grad_norm": float(grad_norm),
        "lr": run.optimizer.param_groups[0]["lr"],
    }


def save(run: Run, step: int) -> Path:
    """Writes checkpoints/STEP in lerobot's layout and points checkpoints/last at it."""
    from lerobot.utils.train_utils import get_step_checkpoint_dir, save_training_state

    ckpt = get_step_checkpoint_dir(run.cfg.output_dir, run.cfg.steps, step)
    pretrained = ckpt / "pretrained_model"
    to_smolvla(run.policy).save_pretrained(pretrained)  # plain SmolVLA: what lerobot-eval loads
    run.preprocessor.save_pretrained(pretrained)
    run.postprocessor.save_pretrained(pretrained)
    save_training_state(ckpt, step, run.optimizer, run.scheduler)
    run.policy.save_pretrained(ckpt / "training_state" / PHR_STATE_DIR)
    (ckpt / "training_state" / RUN_SETTINGS).write_text(json.dumps(run.record) + "\n")
    _link_last(ckpt)
    return ckpt


def _link_last(ckpt: Path) -> None:
    """Points checkpoints/last at `ckpt` as lerobot's `update_last_checkpoint` does (a relative link), but
    atomically: a new link renamed over the old one. lerobot's unlinks the old link first, so a crash between
    the two steps leaves a run of complete checkpoints without `last`, which would read as a first save cut."""
    for stale in ckpt.parent.glob(".last-*"):  # left by a crash while linking
        stale.unlink(missing_ok=True)
    tmp = ckpt.parent / f".last-{os.getpid()}"
    tmp.symlink_to(ckpt.name)
    os.replace(tmp, ckpt.parent / "last")


def train(cfg: TrainConfig) -> list[dict]:
    """Runs (or resumes) training; returns the metrics of the steps run (on every process). The output directory's
    lock and the store's readers lock are held throughout: no second phrvla-train writes into the run, and no
    phrvla-precompute --overwrite replaces the targets under it."""
    with owning(cfg.output_dir), reading(cfg.targets):
        return _train(cfg)


def owning(output_dir: Path):
    """The output directory's lock, taken by the first process of a run (rank 0, read from the environment as
    accelerate reads it, torchrun's or MPI's; the others write nothing):
    a second run into the same directory, or a --resume of it while it runs, is refused (was: both ran to exit 0,
    one's checkpoints overwriting the other's files and its metrics lost)."""
    from accelerate.utils.environment import get_int_from_env

    if get_int_from_env(["RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK", "MV2_COMM_WORLD_RANK"], 0) != 0:  # accelerate's
        return nullcontext()
    try:
        output_dir.parent.mkdir(parents=True, exist_ok=True)
    except OSError:  # nothing can be written there: the run's own checks say so
        return nullcontext()
    busy = (
        f"another phrvla-train is writing {output_dir} now; let it finish (or stop it, then --resume): two runs in "
        "one output directory overwrite each other's checkpoints and metrics"
    )
    return exclusive(beside(output_dir, "train"), busy)


@contextmanager
def writing_failed(cfg: TrainConfig, step: int, what: str) -> Iterator[None]:
    """A failed write (a full disk, a lost mount) as one line saying what is kept (was: safetensors' or the OS's
    traceback). A checkpoint cut short is never linked as checkpoints/last, so a resume starts from the one before."""
    from safetensors import SafetensorError

    try:
        yield
    except (OSError, SafetensorError) as e:
        last = last_checkpoint(cfg.output_dir)
        kept = (
            f"checkpoints/last is still {last.name}: free space, then --resume"
            if last
            else "no checkpoint was saved yet: free space, then run again"
        )
        raise PhrvlaError(f"{what} in {cfg.output_dir} failed at step {step} ({first_line(e)}); {kept}") from e


def _out_of_memory_in_step(run: Run, steps_run: int, why: str) -> str:
    cfg = run.cfg
    todo = (
        "checkpoints saved are kept: resume with more processes at the same global batch (accelerate launch), "
        "or lower --batch-size in a new --output-dir"
        if last_checkpoint(cfg.output_dir) is not None
        else "no checkpoint was saved yet: re-run with a lower --batch-size"
    )
    return (
        f"out of {run.accelerator.device.type} memory at step {run.start_step + steps_run + 1} with --batch-size "
        f"{cfg.batch_size} ({why}); {todo}"
    )


def _train(cfg: TrainConfig) -> list[dict]:
    # e.g. the policy moved to a GPU too small for it
    with naming_out_of_memory(
        lambda why: f"out of {cfg.device} memory building the run ({why}); free the device, or use one with more memory"
    ):
        run = prepare(cfg)
    acc = run.accelerator
    main = acc.is_main_process
    if main:
        cfg.output_dir.mkdir(parents=True, exist_ok=True)
    history = []
    bar = tqdm(total=cfg.steps, initial=run.start_step, disable=not (cfg.progress and main), desc="train", unit="step")
    metrics = _metrics_log(cfg.output_dir / "metrics.jsonl", run.start_step) if main else nullcontext()
    t_data = time.perf_counter()
    # a failed allocation in a step or its held-out check is named, inside: the bar and the log are closed after it
    with bar, metrics as metrics_file, naming_out_of_memory(lambda why: _out_of_memory_in_step(run, len(history), why)):
        for step, batch in enumerate(run.loader, start=run.start_step + 1):
            data_wait = time.perf_counter() - t_data
            t0 = time.perf_counter()
            m = {"step": step, **train_step(run, batch, step)}
            if not math.isfinite(m["loss"]):  # nothing to learn from: stop before a broken checkpoint is saved
                parts = math.isfinite(m["loss_vla"]) and math.isfinite(m["loss_align"])
                weighted = parts and not cfg.lambda_align * m["loss_align"] < torch.finfo(torch.float32).max
                raise PhrvlaError(
                    f"the loss is {m['loss']} at step {step} (action {m['loss_vla']}, alignment {m['loss_align']}); "
                    + (
                        f"lower --lambda ({cfg.lambda_align})"
                        if weighted
                        else f"check the targets with phrvla-inspect {cfg.targets} --check, the dataset's "
                        "meta/stats.json, or lower the learning rate"
                    )
                )
            m["samples_per_s"] = cfg.batch_size * acc.num_processes / max(time.perf_counter() - t0 + data_wait, 1e-9)
            m["data_wait_s"] = data_wait
            if main and ((cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.steps):
                # evaluation must not change the training run (this process's GPU only: fork_rng's default
                # forks every visible one, opening a CUDA context on each from every process)
                with torch.random.fork_rng(devices=[acc.device] if acc.device.type == "cuda" else []):
                    m.update(heldout_r2(run))
            history.append(m)
            if main and (step % cfg.log_every == 0 or step == cfg.steps):
                with writing_failed(cfg, step, "writing metrics.jsonl"):
                    metrics_file.write(json.dumps(m) + "\n")
                    metrics_file.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}", align=f"{m['loss_align']:.4f}", refresh=False)
            if (cfg.save_every and step % cfg.save_every == 0) or step == cfg.steps:
                if main:
                    with writing_failed(cfg, step, f"saving the checkpoint of step {step}"):
                        save(run, step)
                acc.wait_for_everyone()
            t_data = time.perf_counter()
    return history
