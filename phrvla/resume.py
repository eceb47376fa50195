"""What `--resume` reads and checks: the last checkpoint, the settings a resumed run must repeat to see the same
samples, batches and targets, and the full policy (future head included) it continues."""

from __future__ import annotations

import json
import logging
import os
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from phrvla.errors import PhrvlaError, first_line

if TYPE_CHECKING:  # the policy modules load lerobot (seconds): imported where used, so the layout names stay light
    from phrvla.policy.configuration_phrvla import PHRVLAConfig
    from phrvla.policy.modeling_phrvla import PHRVLAPolicy
    from phrvla.store import TargetStore
    from phrvla.train import TrainConfig

log = logging.getLogger(__name__)
PHR_STATE_DIR = "phrvla_policy"  # inside training_state/: the full policy, head included, for --resume
RUN_SETTINGS = "phrvla_run.json"  # inside training_state/: what a resumed run must repeat to reproduce the batches


def last_checkpoint(output_dir: Path) -> Path | None:
    link = Path(output_dir) / "checkpoints" / "last"
    return link.resolve() if link.exists() else None


@contextmanager
def reading_checkpoint(checkpoint: Path):
    """Files of a checkpoint that are missing, cut short or unreadable become one line."""
    from draccus.utils import DecodingError, ParsingError
    from safetensors import SafetensorError

    try:
        yield
    # json.JSONDecodeError is a ValueError; TypeError, AttributeError: a file of another JSON shape (lerobot's
    # deserialize_json_into_object raises TypeError on any mismatch); DecodingError, ParsingError: a policy config
    # draccus cannot read (its type edited, not an object)
    except (
        OSError,
        ValueError,
        KeyError,
        TypeError,
        AttributeError,
        SafetensorError,
        DecodingError,
        ParsingError,
    ) as e:
        raise PhrvlaError(
            f"--resume: checkpoint {checkpoint} is damaged or incomplete ({type(e).__name__}: {first_line(e)}); point "
            f"checkpoints/last at an earlier checkpoint to resume from it, or start a new --output-dir"
        ) from e


def resumed_policy(checkpoint: Path, vlm: str) -> PHRVLAPolicy:
    """The full policy of a checkpoint, every weight loaded (lerobot's default, strict=False, would leave weights the
    checkpoint lacks at their random init, e.g. a future head of another phrvla version); `vlm`: the VLM it was
    built around, as its config names it."""
    from lerobot.configs.policies import PreTrainedConfig

    from phrvla.policy.modeling_phrvla import PHRVLAPolicy, without_vlm_weights
    from phrvla.policy_build import check_vlm

    # its architecture, tokenizer and processor come from the VLM it was built around (every weight from the
    # checkpoint): a VLM moved or deleted since is named here, not read as a damaged checkpoint
    where = (
        "put it back there"
        if Path(vlm).is_absolute()
        else "make it reachable (resume from the directory the run started in, or make the hub id cached)"
    )
    check_vlm(
        vlm,
        "--resume: the checkpoint's policy was built around the VLM",
        f"{where} to resume (its config, tokenizer and processor are read from it)",
    )
    path = checkpoint / "training_state" / PHR_STATE_DIR
    with reading_checkpoint(checkpoint):
        try:
            config = PreTrainedConfig.from_pretrained(path)
            policy = without_vlm_weights(PHRVLAPolicy, config)  # the checkpoint holds the VLM's weights too
            return PHRVLAPolicy._load_as_safetensor(policy, str(path / "model.safetensors"), "cpu", strict=True)
        except RuntimeError as e:
            raise PhrvlaError(
                f"--resume: the checkpoint in {path} does not match this phrvla's policy ({first_line(e)}); it was "
                "written by another phrvla version: start a new --output-dir"
            ) from e


def run_settings(cfg: TrainConfig, accelerator) -> dict:
    """The settings that decide a run's samples, batches and noise, step by step (`StepBatches`, `step_noise`)."""
    return {
        "global_batch": cfg.batch_size * accelerator.num_processes, "seed": cfg.seed,
        "holdout_episodes": cfg.holdout_episodes, "shuffle_targets": cfg.shuffle_targets,
    }  # fmt: skip


def stats_digest(stats: dict) -> str:
    """sha256 of a dataset's normalisation stats (`meta.stats`: feature -> statistic -> array, as float64; None, for
    a dataset without meta/stats.json, which lerobot's normaliser takes as no stats, hashes as empty)."""
    import hashlib

    import numpy as np

    digest = hashlib.sha256()
    for key in sorted(stats or {}):
        for name in sorted(stats[key]):
            digest.update(f"{key}/{name}:".encode())
            digest.update(np.ascontiguousarray(np.asarray(stats[key][name], dtype=np.float64)).tobytes())
    return digest.hexdigest()


def store_identity(store: TargetStore) -> dict:
    """What decides the values of a store's targets: its dataset and its encoder."""
    e = store.attrs["encoder"]
    return {
        "fingerprint": store.attrs["dataset"]["fingerprint"],
        **{k: e.get(k) for k in ("name", "weights_sha256", "config_sha256", "image_size", "num_patches", "dim")},
    }


def policy_start(cfg: TrainConfig) -> dict:
    """What the run's policy was built from: `--vlm-path` or `--policy-path` (`local_path`)."""
    from phrvla.policy_build import local_path

    return {"vlm_path": local_path(cfg.vlm_path), "policy_path": local_path(cfg.policy_path)}


def same_start(recorded: dict, cfg: TrainConfig) -> bool:
    """This command names the start the checkpoint recorded: the same string or absolute path (a directory moved
    away since, given as before), or the same directory by another path (a symbolic link to it)."""
    for key, given in (("vlm_path", cfg.vlm_path), ("policy_path", cfg.policy_path)):
        theirs = recorded[key]
        if (theirs is None) != (given is None):
            return False
        if given is None or theirs in (given, os.path.abspath(given)):
            continue
        if not (Path(theirs).exists() and Path(given).exists() and os.path.samefile(theirs, given)):
            return False
    return True


def check_resumable(cfg: TrainConfig, accelerator, state: Path, store: TargetStore) -> dict | None:
    """Before anything is built: the checkpoint has steps left, and this command repeats its run's settings and
    reads the targets it trained on. Returns the checkpoint's RUN_SETTINGS (None where it predates them)."""
    from lerobot.utils.train_utils import load_training_step

    step = load_training_step(state)
    if not isinstance(step, int) or isinstance(step, bool):  # a hand edit (was: a TypeError traceback)
        raise ValueError(f"training_step.json's step {json.dumps(step)} is not an integer")
    if step >= cfg.steps:
        raise PhrvlaError(f"--resume: the checkpoint is at step {step}, --steps {cfg.steps} leaves nothing to run")
    saved = state / RUN_SETTINGS
    if not saved.is_file():
        log.warning("the checkpoint predates %s: its batch, seed and held-out episodes are not checked", saved.name)
        return None
    record, ours = json.loads(saved.read_text()), run_settings(cfg, accelerator)
    if not isinstance(record, dict):
        raise ValueError(f"{RUN_SETTINGS} is not a JSON object")
    missing = [k for k in ("train_episodes", "heldout_episodes") if "store" in record and k not in record]
    if missing:  # what the run's split is read from (was: a KeyError once the dataset was opened)
        raise KeyError(f"{RUN_SETTINGS} lacks {missing[0]}")
    theirs = {k: record.get(k) for k in ours}
    if theirs != ours:
        raise PhrvlaError(
            f"--resume: the checkpoint was trained with {_differing(theirs, ours)}; a resumed run must repeat them "
            "(the global batch is --batch-size x processes) to see the same samples and batches, or start a new "
            "--output-dir"
        )
    if "store" not in record:  # written before session 11
        log.warning("the checkpoint does not record its store and episodes: they are not checked")
        return None
    theirs, ours = record.get("start"), policy_start(cfg)  # written since session 12
    if theirs is not None and not same_start(theirs, cfg):
        flag = "--vlm-path" if theirs["vlm_path"] is not None else "--policy-path"
        asked = "--vlm-path" if ours["vlm_path"] is not None else "--policy-path"
        raise PhrvlaError(
            f"--resume: the checkpoint's policy was built from {flag} {theirs['vlm_path'] or theirs['policy_path']}, "
            f"this command gives {asked} {ours['vlm_path'] or ours['policy_path']}; a resumed run keeps its policy: "
            "give the same, or start a new --output-dir"
        )
    here = store_identity(store)
    for key, value in record["store"].items():
        if here.get(key) != value:
            what = "dataset fingerprint" if key == "fingerprint" else f"encoder {key}"
            raise PhrvlaError(
                f"--resume: the checkpoint was trained on targets of another store ({what} {value}, {store.path} "
                f"has {here.get(key)}); resume with the --targets it trained on, or start a new --output-dir"
            )
    return record


SETTING_NAMES = {"global_batch": "global batch", "seed": "--seed",
                 "holdout_episodes": "--holdout-episodes", "shuffle_targets": "--shuffle-targets"}  # fmt: skip


def _differing(theirs: dict, ours: dict) -> str:
    """The settings that differ, as flags: "--lambda 0.02, this command asks for --lambda 0.05"."""
    show = lambda v: "+".join(v) if isinstance(v, tuple) else json.dumps(v)  # noqa: E731
    keys = [k for k in ours if theirs.get(k) != ours[k]]
    name = lambda k: SETTING_NAMES.get(k, f"--{k}")  # noqa: E731
    return (
        ", ".join(f"{name(k)} {show(theirs.get(k))}" for k in keys)
        + ", this command asks for "
        + ", ".join(f"{name(k)} {show(ours[k])}" for k in keys)
    )


def check_resumed_settings(cfg: TrainConfig, config: PHRVLAConfig, saved: dict, cameras: tuple[str, ...]) -> None:
    """This command repeats the checkpoint's target settings, and asks for no other policy (`saved`: the policy's
    config.json as the checkpoint holds it)."""
    from phrvla.policy_build import policy_overrides

    ours = {"camera": cameras, "granularity": cfg.granularity, "target": cfg.target_type,
            "lambda": cfg.lambda_align, "horizon": cfg.horizon, "stride": cfg.stride}  # fmt: skip
    theirs = {"camera": tuple(config.target_cameras), "granularity": config.target_granularity,
              "target": config.target_type, "lambda": config.lambda_align, "horizon": config.target_horizon,
              "stride": config.target_stride}  # fmt: skip
    if cfg.lambda_align == 0 and config.lambda_align == 0:  # plain SmolVLA: no head, the target settings unused
        ours, theirs = {"lambda": ours["lambda"]}, {"lambda": theirs["lambda"]}
    if ours != theirs:
        raise PhrvlaError(
            f"--resume: the checkpoint was trained with {_differing(theirs, ours)}; use the same settings or a new "
            "--output-dir"
        )
    # the policy comes from the checkpoint: a --policy-set or --policy-cameras it does not have would go unused.
    # Compared as JSON, as the checkpoint saved them (nested configs and enums included); not the device, which
    # is this run's (--device)
    headless = cfg.lambda_align == 0 and config.lambda_align == 0  # the head's own fields are unused
    for name, value in policy_overrides(cfg).items():
        theirs = saved.get(name)
        if headless and name in ("head_width", "head_num_heads"):
            continue
        if name != "device" and theirs != json.loads(json.dumps(value)):
            raise PhrvlaError(
                f"--resume: the checkpoint's policy has {name}={json.dumps(theirs)}, this command sets "
                f"--policy-set {name}={json.dumps(value)}; a resumed run keeps its policy: drop it or start a new "
                "--output-dir"
            )
    if cfg.policy_cameras is not None:
        from lerobot.configs.types import FeatureType

        seen = sorted(  # SmolVLA's placeholder cameras (`empty_cameras`) are its own, not the dataset's
            k
            for k, f in config.input_features.items()
            if f.type is FeatureType.VISUAL and not k.startswith("observation.images.empty_camera_")
        )
        if sorted(cfg.policy_cameras) != seen:
            raise PhrvlaError(
                f"--resume: the checkpoint's policy sees {', '.join(seen)}, this command asks for --policy-cameras "
                f"{','.join(cfg.policy_cameras)}; a resumed run keeps its policy: drop it or start a new --output-dir"
            )
