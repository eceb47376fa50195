"""V-JEPA 2: per-frame patch tokens of `VJEPA2Model`'s encoder (the predictor is skipped).

V-JEPA 2 embeds tubelets of `tubelet_size` (2) frames. phrvla feeds each frame alone as a still
clip, which `VJEPA2Model` repeats over the tubelet, exactly as it does for any input shorter than a
tubelet (images included). A frame's latent thus depends on that frame only, like SigLIP's, and
Δ-dynamics never mix frames other than t and t+1 nor cross an episode boundary.
"""

from __future__ import annotations

import functools

import torch

from phrvla.encoders.base import FrameEncoder, load_frozen, load_processor
from phrvla.encoders.registry import register_encoder


def _preprocess(processor, frames: torch.Tensor) -> torch.Tensor:
    # frames: (T, 3, H, W) uint8 -> (T, 1, 3, S, S): each frame a one-frame video
    return processor(videos=[f[None] for f in frames], return_tensors="pt")["pixel_values_videos"]


def _frame_size(processor, config) -> tuple[int, int]:
    """(H, W) of the frames the video processor makes: its centre crop, which may differ from the model config's
    `crop_size` (V-JEPA 2's rotary position embeddings take any size); without one, the config's, which
    `phrvla.precompute.check_encoder_output` then checks on the dataset's frames."""
    crop = processor.crop_size if getattr(processor, "do_center_crop", False) else None
    if isinstance(crop, dict) and {"height", "width"} <= crop.keys():
        return int(crop["height"]), int(crop["width"])
    return config.crop_size, config.crop_size


@register_encoder("vjepa2", default_checkpoint="facebook/vjepa2-vitl-fpc64-256")
class VJEPA2Encoder(FrameEncoder):
    """V-JEPA 2 video encoder applied frame by frame; its video processor prepares the frames."""

    def __init__(self, checkpoint: str, device: torch.device):
        from transformers import AutoVideoProcessor, VJEPA2Model

        frozen = load_frozen(VJEPA2Model, checkpoint, accepted_types=("vjepa2",), kind="V-JEPA 2")
        self.processor = load_processor(AutoVideoProcessor, frozen.directory)
        self.model = frozen.model.to(device)
        self.device = device
        config = frozen.config
        height, width = _frame_size(self.processor, config)
        self.info = frozen.describe(
            name="vjepa2",
            processor=self.processor,
            image_size=(height, width),
            patch_size=config.patch_size,
            patch_grid=(height // config.patch_size, width // config.patch_size),
            dim=config.hidden_size,
            frame_latent=(
                "encoder last_hidden_state of the frame as a still clip "
                f"(repeated over the {config.tubelet_size}-frame "
                "tubelet), predictor skipped, patch tokens in row-major grid order"
            ),
        )

    def preprocessor(self):
        return functools.partial(_preprocess, self.processor)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values_videos=pixels, skip_predictor=True).last_hidden_state  # (B, P, D)
