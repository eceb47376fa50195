"""The policy a new run builds: its config fitted to the dataset's features and the store's targets, checked
before anything is built, around a VLM (`--vlm-path`) or from a pretrained SmolVLA (`--policy-path`)."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

from phrvla.errors import PhrvlaError, first_line
from phrvla.paths import missing_path
from phrvla.policy.configuration_phrvla import PHRVLAConfig
from phrvla.policy.modeling_phrvla import PHRVLAPolicy, without_vlm_weights
from phrvla.store import TargetStore

if TYPE_CHECKING:
    from phrvla.train import TrainConfig

log = logging.getLogger(__name__)


def build_policy(cfg: TrainConfig, store: TargetStore, meta, cameras: tuple[str, ...]) -> PHRVLAPolicy:
    """A new run's policy on the CPU: SmolVLA around `--vlm-path` (its pretrained weights), or the pretrained SmolVLA
    of `--policy-path` (every weight from its checkpoint), with a future head for `cameras`' targets."""
    base = pretrained_config(cfg.policy_path) if cfg.policy_path is not None else None
    config = policy_config(cfg, store, meta, cameras, base)
    given = "--vlm-path" if cfg.policy_path is None else f"{cfg.policy_path}'s VLM"
    if any(name == "vlm_model_name" for name, _ in cfg.policy_overrides):  # checked by policy_config
        given = "--policy-set vlm_model_name"
    vlm = check_vlm(config.vlm_model_name, given)
    check_image_size(config, vlm)
    if cfg.policy_path is None:
        return _around_vlm(config, given)
    from phrvla.policy.loading import load_smolvla

    policy = without_vlm_weights(PHRVLAPolicy, config)
    # its own architecture on the CPU, without loading its VLM's weights: the checkpoint holds all of them
    shell = replace(base, load_vlm_weights=False, device="cpu")
    try:
        pretrained = load_smolvla(local_path(cfg.policy_path), shell)
    except (OSError, ValueError) as e:  # e.g. a directory without model.safetensors
        first = first_line(e) or type(e).__name__
        raise PhrvlaError(f"cannot load the weights of pretrained policy {cfg.policy_path} ({first})") from e
    try:
        missing, unexpected = policy.load_state_dict(pretrained.state_dict(), strict=False)
    except RuntimeError as e:  # tensor sizes: a --policy-set that changed the architecture
        first = str(e).split("\n\t")[1] if "\n\t" in str(e) else str(e)
        raise PhrvlaError(f"weights of {cfg.policy_path} do not fit this SmolVLA config ({first})") from e
    if unexpected or any(not k.startswith("future_head.") for k in missing):
        raise PhrvlaError(f"weights of {cfg.policy_path} do not fit SmolVLA ({(unexpected or missing)[0]})")
    return policy


def _around_vlm(config: PHRVLAConfig, given: str) -> PHRVLAPolicy:
    """SmolVLA built around the VLM's pretrained weights, tokenizer and processor; a VLM directory missing or
    cutting one of them short is one line (were: transformers' OSError / KeyError / SafetensorError tracebacks)."""
    from safetensors import SafetensorError

    try:
        return PHRVLAPolicy(config)
    except (OSError, ValueError, KeyError, SafetensorError) as e:
        raise PhrvlaError(
            f"{given} {config.vlm_model_name}: cannot load its weights, tokenizer or processor ({type(e).__name__}: "
            f"{first_line(e) or 'no message'}); download or save the VLM again (save_pretrained of model, tokenizer "
            "and processor)"
        ) from e


def as_built(config: PHRVLAConfig, vlm=None) -> PHRVLAConfig:
    """A copy of `config` as building the policy completes it, and its checkpoint records it: SmolVLA's placeholder
    cameras (`empty_cameras`, lerobot's `validate_features`) and the head width resolved from the action expert's
    (`PHRVLAPolicy`); `vlm`: the VLM's config (None: the head width is left unresolved)."""
    import copy

    config = copy.deepcopy(config)
    config.validate_features()
    if vlm is not None:
        config.resolve_head_width(int(vlm.text_config.hidden_size * config.expert_width_multiplier))  # the expert's
    return config


def policy_config(cfg: TrainConfig, store: TargetStore, meta, cameras: tuple[str, ...], base=None) -> PHRVLAConfig:
    """The run's policy config; `base`: the config of the pretrained SmolVLA it starts from (`--policy-path`)."""
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.utils.constants import OBS_PREFIX

    features = dataset_to_policy_features(meta.features)
    if cfg.policy_cameras is not None:  # e.g. keep a wrist camera as a source of targets only
        visual = [k for k, f in features.items() if f.type is FeatureType.VISUAL]
        unknown = [c for c in cfg.policy_cameras if c not in visual]
        if len(set(cfg.policy_cameras)) < len(cfg.policy_cameras):
            raise PhrvlaError(f"--policy-cameras names a camera twice: {', '.join(cfg.policy_cameras)}")
        if unknown or not cfg.policy_cameras:
            raise PhrvlaError(
                f"--policy-cameras: '{(unknown or [''])[0]}' is not a camera of the dataset; it has {', '.join(visual)}"
            )
        features = {k: f for k, f in features.items() if f.type is not FeatureType.VISUAL or k in cfg.policy_cameras}
    unseen = [k for k, f in features.items() if f.type is FeatureType.VISUAL and not k.startswith(OBS_PREFIX)]
    if unseen:  # lerobot's processors pass a batch's `observation.*` keys only (was: left out without a word)
        raise PhrvlaError(
            f"camera '{unseen[0]}' has no '{OBS_PREFIX}' prefix, and lerobot's processors drop such batch keys, so "
            f"SmolVLA would never see it: name it e.g. '{OBS_PREFIX}images.{unseen[0]}' in the dataset, or leave it "
            "out with --policy-cameras (it can still supply targets, --camera)"
        )
    inputs = {k: f for k, f in features.items() if f.type is not FeatureType.ACTION}
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    kwargs = {}
    if base is not None:  # start from a pretrained SmolVLA: its own settings, fitted to the data
        _check_pretrained_fits(cfg.policy_path, base, inputs, outputs)
        kwargs = {f.name: getattr(base, f.name) for f in fields(base) if f.init}
    kwargs.update(
        # a local VLM by its absolute path: a resume or an evaluation from another directory finds it too
        vlm_model_name=kwargs.get("vlm_model_name", local_path(cfg.vlm_path)),
        # around a VLM: load its pretrained weights (never a silently random backbone); from a pretrained SmolVLA:
        # its own value (lerobot's dtypes follow it), its checkpoint holding every weight (`without_vlm_weights`)
        load_vlm_weights=base.load_vlm_weights if base is not None else True,
        device=cfg.device,
        input_features=inputs,
        output_features=outputs,
        target_cameras=cameras,
        target_granularity=cfg.granularity,
        target_type=cfg.target_type,
        lambda_align=cfg.lambda_align,
        target_horizon=cfg.horizon,
        target_stride=cfg.stride,
        target_num_patches=int(store.attrs["num_patches"]),
        target_dim=int(store.attrs["dim"]),
    )
    kwargs.update(policy_overrides(cfg))
    if kwargs.get("chunk_size", 1) < 1:  # lerobot's own check would advise n_action_steps <= it (its type is checked)
        raise PhrvlaError(f"--policy-set chunk_size must be at least 1, got {kwargs['chunk_size']}")
    try:
        config = PHRVLAConfig(**kwargs)
    except ValueError as e:
        hint = ""
        if "n_action_steps" in str(e) and "chunk_size" in str(e):  # lerobot's own check, in its own words
            if "n_action_steps" in policy_overrides(cfg):
                hint = "; lower --policy-set n_action_steps to at most chunk_size"
            else:
                hint = "; set --policy-set n_action_steps=N too, with N at most chunk_size"
        raise PhrvlaError(f"{str(e).rstrip('.')}{hint}") from e
    if base is None:
        _check_dataset_fits(config, inputs, outputs)
    return config


def _check_dataset_fits(config: PHRVLAConfig, inputs: dict, outputs: dict) -> None:
    """SmolVLA built around a VLM (`--vlm-path`) takes the dataset's state, action and cameras, its states and actions
    zero-padded to max_state_dim / max_action_dim: larger ones, or none, cannot fit (was: a traceback at step 1)."""
    from lerobot.configs.types import FeatureType

    state, action = _state_and_action(inputs, outputs)
    if state > config.max_state_dim or action > config.max_action_dim:
        raise PhrvlaError(
            f"the dataset's states have {state} and its actions {action} dimensions, SmolVLA's max_state_dim is "
            f"{config.max_state_dim} and max_action_dim {config.max_action_dim}; raise them, e.g. --policy-set "
            f"max_state_dim={max(state, config.max_state_dim)} --policy-set "
            f"max_action_dim={max(action, config.max_action_dim)}"
        )
    if not any(f.type is FeatureType.VISUAL for f in inputs.values()):
        raise PhrvlaError("SmolVLA needs camera images; the dataset has no camera the policy sees")


# the PHR config fields phrvla-train sets itself: --policy-set may not set them too
SET_ELSEWHERE = {
    "lambda_align": "--lambda",
    "target_cameras": "--camera",
    "target_granularity": "--granularity",
    "target_type": "--target",
    "target_horizon": "--horizon",
    "target_stride": "--stride",
    "target_num_patches": "the target store (its encoder's patch count)",
    "target_dim": "the target store (its encoder's latent width)",
    "device": "--device",
    "input_features": "the dataset (with --policy-cameras)",
    "output_features": "the dataset",
    "load_vlm_weights": "phrvla (a VLM's weights are always loaded, never left random)",
}


def policy_overrides(cfg: TrainConfig) -> dict:
    """`--policy-set` as config fields, each checked (the last of a field given twice wins)."""
    known = {f.name for f in fields(PHRVLAConfig) if f.init}
    unknown = [k for k, _ in cfg.policy_overrides if k not in known]
    if unknown:
        raise PhrvlaError(f"--policy-set: '{unknown[0]}' is not a SmolVLA/PHR config field; see PHRVLAConfig")
    taken = [k for k, _ in cfg.policy_overrides if k in SET_ELSEWHERE]
    if taken:  # was: the checkpoint recording what was not trained, a traceback, or a broadcast against the targets
        raise PhrvlaError(f"--policy-set: {taken[0]} is set by {SET_ELSEWHERE[taken[0]]}; give it there")
    for name, value in cfg.policy_overrides:
        _check_override(name, value)
    overrides = dict(cfg.policy_overrides)
    own = {k: v for k, v in overrides.items() if k.startswith(("optimizer_", "head_", "scheduler_", "attention_"))}
    if own:  # their ranges, as the config judges them: here, not once the run is built (torch's AdamW)
        try:
            PHRVLAConfig(device="cpu", target_horizon=1, **own)
        except ValueError as e:
            raise PhrvlaError(f"--policy-set: {first_line(e)}") from e
    return overrides


def _check_override(name: str, value) -> None:
    """A `--policy-set` value of its field's annotated type (None, and types JSON cannot write, are left to the
    config to judge): e.g. optimizer_lr=abc is refused here rather than failing deep inside lerobot."""
    import types
    import typing

    kinds = {bool: ((bool,), "true or false"), int: ((int,), "an integer"), float: ((int, float), "a number"),
             str: ((str,), "a string"), Path: ((str,), "a path"), tuple: ((tuple,), "a JSON list"),
             list: ((tuple,), "a JSON list"), dict: ((dict,), "a JSON object")}  # fmt: skip
    hint = typing.get_type_hints(PHRVLAConfig)[name]
    arms = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    arms = [typing.get_origin(a) or a for a in arms if a is not type(None)]
    if value is None or any(a not in kinds for a in arms):
        return
    for accepted, _ in (kinds[a] for a in arms):
        if isinstance(value, accepted) and not (isinstance(value, bool) and bool not in accepted):
            return
    words = " or ".join(kinds[a][1] for a in arms)
    raise PhrvlaError(f"--policy-set {name}: expects {words}, got {json.dumps(value)}")


def _state_and_action(inputs: dict, outputs: dict) -> tuple[int, int]:
    """The dataset's state and action widths, what SmolVLA pads and projects; both features must be there."""
    from lerobot.utils.constants import ACTION, OBS_STATE

    if OBS_STATE not in inputs or ACTION not in outputs:
        raise PhrvlaError(f"SmolVLA needs '{OBS_STATE}' and '{ACTION}' features; the dataset has {sorted(inputs)}")
    return inputs[OBS_STATE].shape[0], outputs[ACTION].shape[0]


def _check_pretrained_fits(path: str, base, inputs: dict, outputs: dict) -> None:
    """What lerobot's `make_policy` allows when it fine-tunes a pretrained SmolVLA on a dataset: the dataset's own
    features (states and actions are zero-padded to the checkpoint's max_state_dim / max_action_dim, frames
    resized to its resize_imgs_with_padding), so only larger states or actions, or no camera at all, cannot fit."""
    from lerobot.configs.types import FeatureType

    state, action = _state_and_action(inputs, outputs)
    if state > base.max_state_dim or action > base.max_action_dim:
        raise PhrvlaError(
            f"pretrained policy {path} expects features of states up to {base.max_state_dim} and actions up to "
            f"{base.max_action_dim} dimensions, the dataset has {state} and {action}; use --vlm-path to train from "
            "the VLM, or a policy with larger max_state_dim / max_action_dim"
        )
    ours = [k for k, f in inputs.items() if f.type is FeatureType.VISUAL]
    theirs = [k for k, f in base.input_features.items() if f.type is FeatureType.VISUAL]
    if not ours:
        raise PhrvlaError(f"pretrained policy {path} expects features with camera images; the dataset has none")
    if ours != theirs:
        log.info("pretrained policy %s saw cameras %s; it is fine-tuned on the dataset's %s", path, theirs, ours)
    try:
        seen = _state_and_action(base.input_features, base.output_features)
    except PhrvlaError:  # a checkpoint that records no state or action feature: nothing to compare
        return
    if seen != (state, action):
        log.info(
            "pretrained policy %s saw states of %d and actions of %d dimensions; it is fine-tuned on the dataset's "
            "%d and %d (zero-padded to %d and %d)", path, *seen, state, action, base.max_state_dim, base.max_action_dim
        )  # fmt: skip


def check_vlm(name: str, what: str, todo: str = ""):
    """The VLM's config, which loads (SmolVLA builds its architecture from it), else one line instead of a
    traceback."""
    from transformers import AutoConfig

    advice = todo or "give a SmolVLM directory, or a hub id that is cached or reachable from here"
    where = Path(name).expanduser()
    if missing_path(name):  # never tried on the hub
        raise PhrvlaError(f"{what} {name}: no such directory; {advice}")
    vlm = None
    try:
        with _quiet_hub_retries():
            vlm = AutoConfig.from_pretrained(local_path(name))
        kind = vlm.model_type
    except (OSError, ValueError) as e:  # no such directory, no such hub id, no network (huggingface_hub errors)
        kind = f"none ({type(e).__name__})"
    if where.is_dir() and not (where / "config.json").is_file():
        kind = "none: the directory has no config.json"  # not the type AutoConfig guessed from its name
    if kind not in ("smolvlm", "idefics3"):  # AutoConfig also guesses a type from the name of an empty directory
        raise PhrvlaError(f"{what} {name}: cannot load a SmolVLM config (model type {kind}); {advice}")
    return vlm


@contextmanager
def _quiet_hub_retries() -> Iterator[None]:
    """huggingface_hub's "Retrying in 1s [Retry 1/5]" warnings stay out of the output while a hub id is looked up
    (where the hub is unreachable they came as some 20 lines before the one-line error)."""
    hub = logging.getLogger("huggingface_hub")
    level = hub.level
    hub.setLevel(logging.ERROR)
    try:
        yield
    finally:
        hub.setLevel(level)


def check_image_size(config: PHRVLAConfig, vlm) -> None:
    """The frames SmolVLM (`vlm`, its config) sees (`resize_imgs_with_padding`, else each camera's own size) make a
    square grid of patches (its patch convolution drops leftover pixels) whose side its pixel shuffle divides (was:
    a reshape or convolution traceback at the first step)."""
    from lerobot.configs.types import FeatureType

    patch, scale = vlm.vision_config.patch_size, vlm.scale_factor
    size = config.resize_imgs_with_padding
    if size is not None:
        sizes_ok = isinstance(size, list | tuple) and len(size) == 2
        if not (sizes_ok and all(type(x) is int and x > 0 for x in size)):
            raise PhrvlaError(f"--policy-set resize_imgs_with_padding: expects [width, height], got {json.dumps(size)}")
        width, height = size  # lerobot's resize_with_pad(img, width, height)
        frames = {f"resize_imgs_with_padding={json.dumps(list(size))}": (height, width)}
    else:  # frames go in at their own size
        frames = {k: tuple(f.shape[-2:]) for k, f in config.input_features.items() if f.type is FeatureType.VISUAL}
    for what, (height, width) in frames.items():
        rows, cols = height // patch, width // patch
        if rows != cols or rows < 1 or rows % scale:
            side = max(1, -(-max(rows, cols) // scale)) * scale * patch
            raise PhrvlaError(
                f"{what}: frames of height {height} and width {width} make {rows} x {cols} patches of {patch} pixels; "
                f"{config.vlm_model_name} needs a square grid whose side is a multiple of {scale}, e.g. --policy-set "
                f"resize_imgs_with_padding=[{side},{side}]"
            )


def pretrained_config(path: str):
    from lerobot.configs.policies import PreTrainedConfig

    if missing_path(path):  # never tried on the hub
        raise PhrvlaError(
            f"--policy-path {path}: no such directory; give a SmolVLA checkpoint directory, e.g. "
            "OUTPUT_DIR/checkpoints/last/pretrained_model, or a hub id like lerobot/smolvla_base"
        )
    where = Path(path).expanduser()
    if where.is_dir() and not (where / "config.json").is_file():  # said here, not also in lerobot's ERROR log line
        raise PhrvlaError(
            f"--policy-path {path}: no config.json there; --policy-path takes a SmolVLA checkpoint, e.g. "
            "OUTPUT_DIR/checkpoints/last/pretrained_model or the hub id lerobot/smolvla_base"
        )
    try:
        with _quiet_hub_retries():
            config = PreTrainedConfig.from_pretrained(local_path(path))
    except Exception as e:
        raise PhrvlaError(
            f"cannot load a pretrained policy config from {path} ({type(e).__name__}); --policy-path takes a SmolVLA "
            "checkpoint, e.g. OUTPUT_DIR/checkpoints/last/pretrained_model or the hub id lerobot/smolvla_base"
        ) from e
    if config.type not in ("smolvla", "phrvla"):
        raise PhrvlaError(f"{path} holds a '{config.type}' policy; --policy-path needs a SmolVLA")
    return config


def local_path(name: str | None) -> str | None:
    """A hub id or directory as a run records it: an existing directory as its absolute path (`~` expanded, which
    neither transformers nor lerobot do; symbolic links kept, so that e.g. `checkpoints/last` stays the same start
    when it moves on), anything else as given."""
    return os.path.abspath(os.path.expanduser(name)) if name is not None and Path(name).expanduser().exists() else name


def warn_if_untrained(store: TargetStore, vlm: str) -> None:
    from phrvla import is_random_init

    if store.attrs["encoder"].get("random_init"):
        log.warning("WARNING: the store's targets come from a randomly initialised encoder (tests/demo)")
    if is_random_init(vlm):
        log.warning("WARNING: the VLM at %s is randomly initialised (built by phrvla.tiny for tests and demos)", vlm)
