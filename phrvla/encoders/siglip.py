"""SigLIP: per-frame patch tokens of `SiglipVisionModel` (`last_hidden_state`)."""

from __future__ import annotations

import functools

import torch

from phrvla.encoders.base import FrameEncoder, load_frozen, load_processor
from phrvla.encoders.registry import register_encoder


def _preprocess(processor, frames: torch.Tensor) -> torch.Tensor:
    # frames: (T, 3, H, W) uint8 -> (T, 3, S, S) float, as processor(images=list(frames)) (tested equal)
    if not _batched(processor):
        return processor(images=frames, return_tensors="pt")["pixel_values"]
    from transformers.image_utils import SizeDict, pil_torch_interpolation_mapping

    x = processor.resize(
        frames, size=SizeDict(**processor.size), interpolation=pil_torch_interpolation_mapping[processor.resample]
    )
    mean, std = (tuple(v) if isinstance(v, list) else v for v in (processor.image_mean, processor.image_std))
    return processor.rescale_and_normalize(
        x, processor.do_rescale, processor.rescale_factor, processor.do_normalize, mean, std
    )


def _batched(processor) -> bool:
    """A fast processor whose steps are resize, rescale, normalize: its own methods run on the whole batch.

    (Its `__call__` splits a batch into frames and stacks them again twice, which costs as much as the resize.)
    """
    from transformers.image_processing_utils_fast import BaseImageProcessorFast

    steps = ("do_center_crop", "do_pad")
    return (
        isinstance(processor, BaseImageProcessorFast)
        and processor.do_resize
        and set(processor.size) == {"height", "width"}
        and not any(getattr(processor, k, None) for k in steps)
    )


@register_encoder("siglip", default_checkpoint="google/siglip-base-patch16-224")
class SiglipEncoder(FrameEncoder):
    """SigLIP vision tower; the checkpoint's own image processor prepares the decoded RGB frames."""

    def __init__(self, checkpoint: str, device: torch.device):
        from transformers import AutoImageProcessor, SiglipVisionModel

        frozen = load_frozen(
            SiglipVisionModel, checkpoint, accepted_types=("siglip", "siglip_vision_model"), kind="SigLIP vision"
        )
        self.processor = load_processor(AutoImageProcessor, frozen.directory, use_fast=True)
        self.model = frozen.model.to(device)
        self.model.vision_model.use_head = False  # the pooled output is not a target: skip its attention head
        self.device = device
        vc = self.model.config  # SiglipVisionConfig
        grid = vc.image_size // vc.patch_size
        self.info = frozen.describe(
            name="siglip",
            processor=self.processor,
            image_size=(vc.image_size, vc.image_size),
            patch_size=vc.patch_size,
            patch_grid=(grid, grid),
            dim=vc.hidden_size,
            frame_latent="last_hidden_state of the frame alone, patch tokens in row-major grid order",
        )

    def preprocessor(self):
        return functools.partial(_preprocess, self.processor)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixels).last_hidden_state  # (B, P, D)
