"""The frozen-encoder interface and the checkpoint checks every encoder shares."""

from __future__ import annotations

import hashlib
import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from phrvla import RANDOM_INIT_FLAG
from phrvla.errors import MissingPathError, PhrvlaError
from phrvla.paths import missing_path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderInfo:
    """What a target store records about the encoder that produced it."""

    name: str  # registry name, e.g. "siglip"
    checkpoint: str  # --encoder-path as given (hub id or directory)
    source: str  # "local" or "hub"
    resolved_path: str  # directory the weights were read from
    revision: str | None  # hub commit for hub checkpoints, None for local directories
    weights_sha256: str  # sha256 over the checkpoint's weight files, in name order
    config_sha256: str  # sha256 over its model and preprocessing configs (CONFIG_FILES), in name order
    random_init: bool  # True when the checkpoint was built untrained (tests, demos)
    model_class: str  # transformers class used
    preprocessing: str  # processor class applied to decoded RGB frames
    num_parameters: int
    image_size: tuple[int, int]  # (H, W) the encoder sees
    patch_size: int
    patch_grid: tuple[int, int]  # (rows, cols) of patch tokens; P = rows * cols
    dim: int  # latent width D
    frame_latent: str  # how one frame's latent is formed

    @property
    def num_patches(self) -> int:
        return self.patch_grid[0] * self.patch_grid[1]

    def to_json(self) -> dict:
        d = asdict(self)
        d["image_size"], d["patch_grid"] = list(self.image_size), list(self.patch_grid)
        d["num_patches"] = self.num_patches
        return d


class FrameEncoder(ABC):
    """A frozen vision encoder that maps single RGB frames to patch latents.

    `preprocessor()` is a picklable function that runs on the CPU in decode workers; `encode`
    runs on `device` in the main process.
    """

    info: EncoderInfo
    device: torch.device

    @abstractmethod
    def preprocessor(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """A picklable function: uint8 frames (T, 3, H, W) -> model input with leading dim T."""

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames (T, 3, H, W) -> model input with leading dim T."""
        return self.preprocessor()(frames)

    @abstractmethod
    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """Model input (B, ...) on `device` -> patch latents (B, P, D), any float dtype."""

    @torch.inference_mode()
    def encode(self, pixels: torch.Tensor) -> torch.Tensor:
        """Model input (B, ...) -> float32 patch latents (B, P, D) on the CPU; bf16 autocast on CUDA."""
        pixels = pixels.to(self.device, non_blocking=True)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.device.type == "cuda"):
            out = self.forward(pixels)
        return out.float().cpu()


def resolve_checkpoint(path: str) -> tuple[Path, str, str | None]:
    """Finds the directory of a checkpoint given as a local directory or a hub id.

    Returns:
        (directory, "local" | "hub", hub revision or None).
    """
    if missing_path(path):
        raise MissingPathError(
            f"encoder path {path} does not exist; pass a checkpoint directory or a hub id like org/name"
        )
    p = Path(path).expanduser()
    if p.exists():
        if not p.is_dir():
            raise PhrvlaError(
                f"encoder path {path} is a file; pass the checkpoint directory (the one with config.json)"
            )
        return p.resolve(), "local", None
    from huggingface_hub import snapshot_download

    patterns = ["*.json", "*.safetensors", "*.txt", "*.model"]
    try:
        local = snapshot_download(path, allow_patterns=patterns, local_files_only=True)
    except Exception:
        try:
            local = snapshot_download(path, allow_patterns=patterns)
        except Exception as e:
            raise PhrvlaError(
                f"encoder '{path}' is neither a local directory nor reachable on the hub ({type(e).__name__}); "
                "download it where the hub is reachable and pass --encoder-path DIR"
            ) from e
    return Path(local), "hub", Path(local).name


CONFIG_FILES = ("config.json", "preprocessor_config.json", "processor_config.json", "video_preprocessor_config.json")


def config_sha256(directory: Path) -> str:
    """sha256 over the model and preprocessing config files a checkpoint has (`CONFIG_FILES`), in name order: two
    checkpoints of the same weights that normalise or resize frames differently give different latents."""
    h = hashlib.sha256()
    for name in sorted(CONFIG_FILES):
        if (directory / name).is_file():
            h.update(name.encode() + b"\0" + (directory / name).read_bytes())
    return "sha256:" + h.hexdigest()


def weights_sha256(directory: Path) -> str:
    """sha256 over the weight files of a checkpoint (safetensors preferred), in name order."""
    files = sorted(directory.glob("*.safetensors")) or sorted(directory.glob("*.bin"))
    if not files:
        raise PhrvlaError(
            f"{directory} holds no weight files (*.safetensors); refusing to run an encoder without weights"
        )
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        with f.open("rb") as fh:
            while block := fh.read(1 << 22):
                h.update(block)
    return "sha256:" + h.hexdigest()


@dataclass
class Frozen:
    """A loaded frozen model and where its weights came from."""

    model: torch.nn.Module  # eval mode, requires_grad False
    config: object  # the checkpoint's transformers config
    directory: Path
    provenance: dict  # EncoderInfo's checkpoint, source, resolved_path, revision, two sha256s, random_init

    def describe(self, *, name: str, processor, **geometry) -> EncoderInfo:
        """The EncoderInfo of this model; `geometry` gives image_size, patch_size, patch_grid, dim, frame_latent."""
        return EncoderInfo(
            name=name,
            **self.provenance,
            model_class=type(self.model).__name__,
            preprocessing=type(processor).__name__,
            num_parameters=sum(p.numel() for p in self.model.parameters()),
            **geometry,
        )


def load_frozen(model_cls, checkpoint: str, *, accepted_types: tuple[str, ...], kind: str) -> Frozen:
    """Loads a transformers model and refuses checkpoints that are the wrong kind or lack weights.

    Args:
        model_cls: transformers model class, e.g. `SiglipVisionModel`.
        checkpoint: hub id or checkpoint directory (`--encoder-path`).
        accepted_types: `config.model_type` values that hold this encoder.
        kind: human name used in messages, e.g. "SigLIP vision".
    """
    from transformers import AutoConfig

    directory, source, revision = resolve_checkpoint(checkpoint)
    if not (directory / "config.json").is_file():
        raise PhrvlaError(f"{directory} is not a Hugging Face model directory (no config.json)")
    digest = weights_sha256(directory)
    try:
        config = AutoConfig.from_pretrained(directory, trust_remote_code=False)  # never a checkpoint's own code
    except Exception as e:
        raise PhrvlaError(f"cannot read the model config in {directory}: {type(e).__name__}: {e}") from e
    if config.model_type not in accepted_types:
        raise PhrvlaError(
            f"{directory} holds a '{config.model_type}' model, not a {kind} model ({' or '.join(accepted_types)})"
        )
    try:
        model, loading = model_cls.from_pretrained(directory, output_loading_info=True)
    except Exception as e:
        raise PhrvlaError(f"cannot load {kind} weights from {directory}: {type(e).__name__}: {e}") from e
    if loading["missing_keys"]:
        raise PhrvlaError(
            f"checkpoint {directory} lacks weights for {len(loading['missing_keys'])} parameters "
            f"(e.g. {loading['missing_keys'][0]}); refusing to run with randomly initialised weights"
        )
    model.eval().requires_grad_(False)
    random_init = bool(getattr(config, RANDOM_INIT_FLAG, False))
    if random_init:
        log.warning(
            "WARNING: encoder weights in %s are randomly initialised (built by phrvla.tiny for tests and demos); "
            "its latents carry no pretrained meaning",
            directory,
        )
    provenance = {
        "checkpoint": checkpoint,
        "source": source,
        "resolved_path": str(directory),
        "revision": revision,
        "weights_sha256": digest,
        "config_sha256": config_sha256(directory),
        "random_init": random_init,
    }
    return Frozen(model=model, config=config, directory=directory, provenance=provenance)


def load_processor(loader, directory: Path, **kwargs):
    """Loads the checkpoint's own processor (`AutoImageProcessor` / `AutoVideoProcessor`)."""
    try:
        return loader.from_pretrained(directory, trust_remote_code=False, **kwargs)
    except Exception as e:
        raise PhrvlaError(
            f"cannot load the preprocessing config of {directory} ({type(e).__name__}); the checkpoint must ship "
            "its processor (preprocessor_config.json or video_preprocessor_config.json)"
        ) from e
