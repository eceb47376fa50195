"""Export: a trained PHR-VLA policy becomes a plain SmolVLA checkpoint (no head, config type smolvla)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from phrvla.policy.modeling_phrvla import PHRVLAPolicy, without_vlm_weights


def to_smolvla(policy: PHRVLAPolicy) -> SmolVLAPolicy:
    """The same network without the future head, as lerobot's own `SmolVLAPolicy`."""
    cfg = policy.config
    smol_cfg = SmolVLAConfig(**{f.name: getattr(cfg, f.name) for f in fields(SmolVLAConfig) if f.init})
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("future_head.")}
    with torch.random.fork_rng(devices=[]):  # the shell's random init (on the CPU): keep the training RNG untouched
        # a shell in lerobot's dtypes, its config keeping load_vlm_weights: lerobot rebuilds it exactly as trained
        plain = without_vlm_weights(SmolVLAPolicy, smol_cfg)
    for name, t in [*plain.named_parameters(), *plain.named_buffers()]:
        if name in state:
            t.data = t.data.to(state[name].dtype)  # the trained tensors' dtypes, whatever the shell's
    plain.load_state_dict(state, strict=True)
    return plain.to(next(policy.parameters()).device)


def export_smolvla(policy: PHRVLAPolicy, out_dir: str | Path) -> Path:
    """Writes `out_dir` as lerobot writes a SmolVLA checkpoint (config.json + model.safetensors)."""
    out_dir = Path(out_dir)
    to_smolvla(policy).save_pretrained(out_dir)
    return out_dir
