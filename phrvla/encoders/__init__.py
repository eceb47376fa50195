"""Frozen vision encoders, found by name in a registry."""

from phrvla.encoders import siglip, vjepa2  # noqa: F401  (registers the encoders)
from phrvla.encoders.base import EncoderInfo, FrameEncoder
from phrvla.encoders.registry import ENCODERS, load_encoder, register_encoder

__all__ = ["ENCODERS", "EncoderInfo", "FrameEncoder", "load_encoder", "register_encoder"]
