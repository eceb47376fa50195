"""Encoder registry: one decorated class per file adds an encoder to `phrvla-precompute`."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from phrvla.errors import PhrvlaError


@dataclass(frozen=True)
class EncoderEntry:
    cls: type
    default_checkpoint: str


ENCODERS: dict[str, EncoderEntry] = {}


def register_encoder(name: str, *, default_checkpoint: str):
    """Class decorator that registers a `FrameEncoder` under `name`."""

    def wrap(cls):
        ENCODERS[name] = EncoderEntry(cls=cls, default_checkpoint=default_checkpoint)
        return cls

    return wrap


def load_encoder(name: str, checkpoint: str | None, device: str | torch.device):
    """Builds the registered encoder `name` from `checkpoint` (None: its default checkpoint)."""
    if name not in ENCODERS:
        raise PhrvlaError(f"unknown encoder '{name}'; choose one of: {', '.join(sorted(ENCODERS))}")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise PhrvlaError("--device cuda was given but no CUDA device is available; use --device cpu")
    entry = ENCODERS[name]
    return entry.cls(checkpoint or entry.default_checkpoint, device)
