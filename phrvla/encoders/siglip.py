"""SigLIP: per-frame patch tokens of `SiglipVisionModel` (`last_hidden_state`)."""

from __future__ import annotations

import torch

from phrvla.encoders.base import EncoderInfo, FrameEncoder, load_frozen, resolve_checkpoint, weights_sha256
from phrvla.encoders.registry import register_encoder


@register_encoder("siglip", default_checkpoint="google/siglip-base-patch16-224")
class SiglipEncoder(FrameEncoder):
    """SigLIP vision tower; the checkpoint's own image processor prepares the decoded RGB frames."""

    def __init__(self, checkpoint: str, device: torch.device):
        from transformers import AutoImageProcessor, SiglipVisionModel

        directory, source, revision = resolve_checkpoint(checkpoint)
        model, config, random_init = load_frozen(
            SiglipVisionModel, directory, accepted_types=("siglip", "siglip_vision_model"), kind="SigLIP vision"
        )
        self.processor = AutoImageProcessor.from_pretrained(directory, use_fast=True)
        self.model = model.to(device)
        self.device = device
        vc = self.model.config  # SiglipVisionConfig
        grid = vc.image_size // vc.patch_size
        self.info = EncoderInfo(
            name="siglip",
            checkpoint=checkpoint,
            source=source,
            resolved_path=str(directory),
            revision=revision,
            weights_sha256=weights_sha256(directory),
            random_init=random_init,
            model_class=type(self.model).__name__,
            preprocessing=type(self.processor).__name__,
            num_parameters=sum(p.numel() for p in self.model.parameters()),
            image_size=(vc.image_size, vc.image_size),
            patch_size=vc.patch_size,
            patch_grid=(grid, grid),
            dim=vc.hidden_size,
            frame_latent="last_hidden_state of the frame alone, patch tokens in row-major grid order",
        )

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        # frames: (T, 3, H, W) uint8 -> (T, 3, S, S) float
        return self.processor(images=list(frames), return_tensors="pt")["pixel_values"]

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixels).last_hidden_state  # (B, P, D)
