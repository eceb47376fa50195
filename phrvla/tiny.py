"""Debug-sized models and synthetic datasets, built offline, for tests, benchmarks and the demo.

Every model built here is randomly initialised and says so: its config carries
`phrvla_random_init = True`, which the encoder loader reports and target stores record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phrvla import RANDOM_INIT_FLAG

DEMO_SIGLIP = {"image_size": 64, "patch_size": 16, "hidden_size": 64}  # the demo's tiny encoder: 16 x 64 latents


def build_siglip(
    path: str | Path,
    *,
    image_size: int = 32,
    patch_size: int = 8,
    hidden_size: int = 32,
    num_layers: int = 2,
    num_heads: int = 2,
    seed: int = 0,
) -> Path:
    """Saves a random-weight SigLIP (vision + text, like the hub checkpoints) and its image processor.

    The defaults are tiny; `image_size=224, patch_size=16, hidden_size=768, num_layers=12,
    num_heads=12` gives the SigLIP-base vision architecture (for timing only).
    """
    import torch
    from transformers import SiglipConfig, SiglipImageProcessor, SiglipModel

    torch.manual_seed(seed)
    config = SiglipConfig(
        text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2},
        vision_config={
            "image_size": image_size,
            "patch_size": patch_size,
            "hidden_size": hidden_size,
            "intermediate_size": 4 * hidden_size,
            "num_hidden_layers": num_layers,
            "num_attention_heads": num_heads,
        },
    )
    setattr(config, RANDOM_INIT_FLAG, True)
    path = Path(path)
    SiglipModel(config).save_pretrained(path)
    SiglipImageProcessor(size={"height": image_size, "width": image_size}).save_pretrained(path)
    return path


def synthetic_encoder(num_patches: int, dim: int) -> dict:
    """The store attributes of an encoder that never ran, for stores of synthetic latents (benchmarks, unit tests):
    every field a store records, named `synthetic` and marked random_init, so no summary takes them for a model's."""
    from phrvla.encoders.base import EncoderInfo

    none = "none (synthetic latents, no encoder ran)"
    return EncoderInfo(
        name="synthetic", checkpoint=none, source="local", resolved_path=none, revision=None, weights_sha256=none,
        config_sha256=none, random_init=True, model_class=none, preprocessing=none, num_parameters=0,
        image_size=(1, num_patches), patch_size=1, patch_grid=(1, num_patches), dim=dim, frame_latent=none,
    ).to_json()  # fmt: skip


def build_vjepa2(
    path: str | Path,
    *,
    crop_size: int = 32,
    patch_size: int = 16,
    hidden_size: int = 32,
    num_layers: int = 2,
    num_heads: int = 2,
    seed: int = 0,
) -> Path:
    """Saves a random-weight V-JEPA 2 (tubelet 2) and its video processor."""
    import torch
    from transformers import VJEPA2Config, VJEPA2Model, VJEPA2VideoProcessor

    torch.manual_seed(seed)
    config = VJEPA2Config(
        crop_size=crop_size,
        patch_size=patch_size,
        tubelet_size=2,
        frames_per_clip=2,
        hidden_size=hidden_size,
        num_hidden_layers=num_layers,
        num_attention_heads=num_heads,
        mlp_ratio=2.0,
        pred_hidden_size=16,
        pred_num_hidden_layers=1,
        pred_num_attention_heads=2,
        pred_num_mask_tokens=2,
    )
    setattr(config, RANDOM_INIT_FLAG, True)
    path = Path(path)
    VJEPA2Model(config).save_pretrained(path)
    VJEPA2VideoProcessor(crop_size=crop_size).save_pretrained(path)
    return path


@dataclass
class SyntheticSpec:
    """A synthetic LeRobot dataset: a bright square moves across each camera's frames."""

    episode_lengths: list[int] = field(default_factory=lambda: [7, 12, 5])
    cameras: dict[str, tuple[int, int]] = field(
        default_factory=lambda: {"observation.images.wrist": (64, 64), "observation.images.front": (48, 64)}
    )  # key -> (height, width)
    fps: int = 10
    square: int = 12  # side of the moving square, in pixels
    seed: int = 0
    video_files_size_in_mb: float | None = None  # small values put each episode in its own video file
    image_cameras: tuple[str, ...] = ()  # cameras stored as images (PNG in the data files) rather than video
    data_files_size_in_mb: float | None = None  # small values spread the episodes over several data files
    # "wrap": the square runs diagonally and wraps around; "left-right": even episodes move it right, odd
    # ones left, at `speed` pixels per frame, and the task text says which (so the future is predictable);
    # "fade": the square stays in the middle and even episodes brighten it, odd ones dim it, linearly over the
    # episode (the task text says "up" or "down")
    motion: str = "wrap"
    speed: int = 3
    # state and action: "phase": state (phase, episode, 0, 1), action (1 - phase, phase, 0, 0); "square": state is
    # the square's (column, row, brightness) in the first camera, each in [0, 1], and 1; the action is its next
    # (column, row, brightness) and 0: the action is what moves (or fades) the square
    signals: str = "phase"


def square_position(
    spec: SyntheticSpec, camera_index: int, episode: int, t: int, hw: tuple[int, int]
) -> tuple[int, int]:
    """Top-left (row, col) of the moving square; a pure function so tests can locate it."""
    h, w = hw
    span_r, span_c = max(h - spec.square, 1), max(w - spec.square, 1)
    if spec.motion == "fade":
        return span_r // 2, span_c // 2
    if spec.motion == "left-right":
        c = min(spec.speed * t, span_c)
        return (span_r // 2 + 3 * (episode // 2)) % span_r, c if episode % 2 == 0 else span_c - c
    r = (3 * t + 5 * episode + 7 * camera_index) % span_r
    c = (4 * t + 11 * episode) % span_c
    return r, c


def square_brightness(spec: SyntheticSpec, episode: int, t: int) -> float:
    """Brightness of the square in [0, 1]: 1 except for the "fade" motion."""
    if spec.motion != "fade":
        return 1.0
    level = min(max(t / max(spec.episode_lengths[episode] - 1, 1), 0.0), 1.0)
    return level if episode % 2 == 0 else 1.0 - level


def task_text(spec: SyntheticSpec, episode: int) -> str:
    if spec.motion == "fade":
        return f"move the square {'up' if episode % 2 == 0 else 'down'}"
    if spec.motion == "left-right":
        return f"move the square {'right' if episode % 2 == 0 else 'left'}"
    return f"move the square ({episode % 2})"


def synthetic_frame(spec: SyntheticSpec, camera_index: int, episode: int, t: int, hw: tuple[int, int]) -> np.ndarray:
    """The (H, W, 3) uint8 frame of a camera at step t of an episode."""
    rng = np.random.default_rng([spec.seed, camera_index, episode])
    h, w = hw
    frame = np.empty((h, w, 3), np.uint8)
    frame[:] = rng.integers(30, 120, size=3, dtype=np.uint8)  # per-episode background colour
    r, c = square_position(spec, camera_index, episode, t, hw)
    colour = np.array((250, 240, 60)) * (0.2 + 0.8 * square_brightness(spec, episode, t))
    frame[r : r + spec.square, c : c + spec.square] = np.round(colour).astype(np.uint8)
    return frame


def _signals(spec: SyntheticSpec, episode: int, t: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """(state, action) of step t, both (4,) float32."""
    if spec.signals == "square":
        hw = next(iter(spec.cameras.values()))
        span = np.array([max(hw[1] - spec.square, 1), max(hw[0] - spec.square, 1)], np.float32)
        now, nxt = (
            [*(np.array(square_position(spec, 0, episode, s, hw)[::-1]) / span), square_brightness(spec, episode, s)]
            for s in (t, t + 1)
        )
        return np.array([*now, 1], np.float32), np.array([*nxt, 0], np.float32)
    if spec.signals != "phase":
        raise ValueError(f"signals must be 'phase' or 'square', got {spec.signals!r}")
    phase = np.float32(t / max(length - 1, 1))
    return np.array([phase, episode, 0, 1], np.float32), np.array([1 - phase, phase, 0, 0], np.float32)


def make_dataset(root: str | Path, *, repo_id: str = "phrvla/synthetic", spec: SyntheticSpec | None = None):
    """Records a synthetic LeRobot v3.0 dataset with lerobot's own writer (AV1 videos; PNG images in the data files
    for `spec.image_cameras`).

    Returns:
        The `LeRobotDataset` that was written.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.dataset import drop_empty_image_dirs

    spec = spec or SyntheticSpec()
    features = {
        key: {
            "dtype": "image" if key in spec.image_cameras else "video",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        for key, (h, w) in spec.cameras.items()
    }
    features["observation.state"] = {"dtype": "float32", "shape": (4,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (4,), "names": None}
    ds = LeRobotDataset.create(repo_id=repo_id, fps=spec.fps, features=features, root=root)
    if spec.video_files_size_in_mb is not None or spec.data_files_size_in_mb is not None:
        ds.meta.update_chunk_settings(
            video_files_size_in_mb=spec.video_files_size_in_mb, data_files_size_in_mb=spec.data_files_size_in_mb
        )  # None keeps lerobot's default
    for e, length in enumerate(spec.episode_lengths):
        for t in range(length):
            frame = {key: synthetic_frame(spec, ci, e, t, hw) for ci, (key, hw) in enumerate(spec.cameras.items())}
            frame["observation.state"], frame["action"] = _signals(spec, e, t, length)
            frame["task"] = task_text(spec, e)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    drop_empty_image_dirs(root)
    return ds


SMOLVLM_SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def build_smolvlm(
    path: str | Path,
    *,
    hidden_size: int = 64,
    num_layers: int = 4,
    num_heads: int = 4,
    num_kv_heads: int = 2,
    vision_hidden_size: int = 32,
    image_size: int = 64,
    patch_size: int = 16,
    scale_factor: int = 2,
    intermediate_size: int | None = None,
    vision_intermediate_size: int | None = None,
    vision_num_layers: int = 2,
    vision_num_heads: int = 2,
    rope_theta: float = 10000.0,
    seed: int = 0,
) -> Path:
    """Saves a random-weight SmolVLM (llama text model, SigLIP-like vision) with tokenizer and processor.

    The tokenizer is a word-level one over a small vocabulary plus SmolVLM's image special tokens,
    which SmolVLA's processor needs. `SmolVLAConfig(vlm_model_name=path, load_vlm_weights=False)`
    builds a SmolVLA around it offline.
    """
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMForConditionalGeneration,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    torch.manual_seed(seed)
    path = Path(path)
    words = "a the move pick place put open close push pull square cube red blue green to of on in and".split()
    words += "left right up down".split()
    specials = ["<pad>", "<unk>", "<|im_start|>", "<row_1_col_1>", *SMOLVLM_SPECIAL_TOKENS.values()]
    vocab = {tok: i for i, tok in enumerate(specials + words + [str(i) for i in range(10)] + list("(),.:"))}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(), pre_tokenizers.Digits(True)])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        extra_special_tokens=SMOLVLM_SPECIAL_TOKENS,
    )
    image_seq_len = (image_size // patch_size) ** 2 // scale_factor**2
    config = SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": hidden_size,
            "intermediate_size": intermediate_size or 2 * hidden_size,
            "num_hidden_layers": num_layers,
            "num_attention_heads": num_heads,
            "num_key_value_heads": num_kv_heads,
            "head_dim": hidden_size // num_heads,
            "vocab_size": len(vocab),
            "max_position_embeddings": 512,
            "rope_theta": rope_theta,
        },
        vision_config={
            "hidden_size": vision_hidden_size,
            "intermediate_size": vision_intermediate_size or 2 * vision_hidden_size,
            "num_hidden_layers": vision_num_layers,
            "num_attention_heads": vision_num_heads,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        scale_factor=scale_factor,
        image_token_id=vocab["<image>"],
        vocab_size=len(vocab),
        pad_token_id=vocab["<pad>"],
    )
    setattr(config, RANDOM_INIT_FLAG, True)
    SmolVLMForConditionalGeneration(config).save_pretrained(path)
    image_processor = SmolVLMImageProcessor(
        do_resize=True,
        size={"longest_edge": image_size},
        do_image_splitting=False,
        max_image_size={"longest_edge": image_size},
    )
    processor = SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=image_seq_len,
    )
    processor.save_pretrained(path)
    return path


# SmolVLM2-500M's architecture from its public description (random weights, for timing only; the
# word-level test vocabulary stands in for its 49,280 tokens, which only the unused LM head would feel)
SMOLVLM2_500M = {
    "hidden_size": 960,
    "intermediate_size": 2560,
    "num_layers": 32,
    "num_heads": 15,
    "num_kv_heads": 5,
    "vision_hidden_size": 768,
    "vision_intermediate_size": 3072,
    "vision_num_layers": 12,
    "vision_num_heads": 12,
    "image_size": 512,
    "patch_size": 16,
    "scale_factor": 4,
    "rope_theta": 100000.0,
}

SMOLVLA_DEBUG = {  # a debug-sized SmolVLA: 2 VLM layers, chunks of 10 actions, 64 px images
    "num_vlm_layers": 2,
    "chunk_size": 10,
    "n_action_steps": 10,
    "resize_imgs_with_padding": (64, 64),
    "max_state_dim": 8,
    "max_action_dim": 8,
}


def smolvla_kwargs(
    vlm_path: str | Path,
    *,
    image_size: int = 64,
    chunk_size: int = 10,
    state_dim: int = 4,
    action_dim: int = 4,
    cameras: tuple[str, ...] = ("observation.images.wrist",),
) -> dict:
    """Keyword arguments of a debug-sized SmolVLA config (features included) around `build_smolvlm`'s VLM."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)) for cam in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return {
        **SMOLVLA_DEBUG,
        "vlm_model_name": str(vlm_path),
        "load_vlm_weights": False,
        "chunk_size": chunk_size,
        "n_action_steps": chunk_size,
        "resize_imgs_with_padding": (image_size, image_size),
        "device": "cpu",
        "input_features": inputs,
        "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    }
