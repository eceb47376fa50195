"""`PHRVLAPolicy`: SmolVLA whose action-token latents also feed a training-only future head.

z_t is the input of SmolVLA's `action_out_proj` in the training forward pass, (B, chunk, E),
captured with a forward pre-hook (no copy of lerobot's modeling code). The loss is
L = L_VLA + lambda_align * masked MSE(g(z_t), y); with lambda_align = 0 there is no head and the
policy is plain SmolVLA.
"""

from __future__ import annotations

from typing import TypeVar

import torch
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from phrvla.policy.configuration_phrvla import PHRVLAConfig
from phrvla.policy.future_head import FutureHead, masked_mse

TARGET = "phr.target"  # (B, H, N, D) float: the targets of the supervised future steps
TARGET_MASK = "phr.target_mask"  # (B, H) bool: the step lies inside the sample's episode
P = TypeVar("P", bound=SmolVLAPolicy)


class PHRVLAPolicy(SmolVLAPolicy):
    """SmolVLA plus the PHR future head (training only; `export.py` writes a plain SmolVLA)."""

    config_class = PHRVLAConfig
    name = "phrvla"

    def __init__(self, config: PHRVLAConfig, **kwargs):
        super().__init__(config, **kwargs)  # builds SmolVLA exactly as lerobot does (same RNG use)
        self.future_head = None
        if config.lambda_align > 0:
            expert_width = self.model.vlm_with_expert.expert_hidden_size
            config.resolve_head_width(expert_width)  # resolved here, so the saved config records it
            self.future_head = FutureHead(
                in_dim=expert_width,
                horizon=config.target_horizon,
                num_tokens=config.target_tokens,
                out_dim=config.target_dim,
                width=config.head_width,
                num_heads=config.head_num_heads,
            )

    def forward(
        self, batch: dict[str, torch.Tensor], noise=None, time=None, reduction: str = "mean", align_denominator=None
    ) -> tuple[torch.Tensor, dict]:
        """Training loss; keeps lerobot's contract: returns (loss, loss_dict of floats).

        `noise` and `time` are passed to SmolVLA's flow matching (the trainer derives them from the
        seed and step; tests fix them). `align_denominator`: see `masked_mse` (data-parallel runs).
        """
        if self.future_head is None:
            loss, info = super().forward(batch, noise=noise, time=time, reduction=reduction)
            info.update(loss_vla=info["loss"], loss_align=0.0)
            return loss, info
        if reduction != "mean":
            raise ValueError("the PHR loss supports reduction='mean' only")
        loss_vla, info, z = self._vla_forward(batch, noise, time)
        pred = self.future_head(z)  # (B, H, N, D)
        loss_align = masked_mse(pred, batch[TARGET], batch[TARGET_MASK], align_denominator)
        loss = loss_vla + self.config.lambda_align * loss_align
        info.update(loss=loss.item(), loss_vla=loss_vla.item(), loss_align=loss_align.item())
        return loss, info

    def predict_future(self, batch: dict[str, torch.Tensor], noise=None, time=None) -> torch.Tensor:
        """The head's prediction (B, H, N, D) for a batch, as in training (for held-out checks)."""
        if self.future_head is None:
            raise ValueError("this policy has no future head (lambda_align = 0)")
        return self.future_head(self._vla_forward(batch, noise, time)[2])

    def _vla_forward(self, batch, noise, time) -> tuple[torch.Tensor, dict, torch.Tensor]:
        """SmolVLA's training forward; returns (L_VLA, its loss dict, z_t (B, chunk, E) float32)."""
        captured: list[torch.Tensor] = []
        hook = self.model.action_out_proj.register_forward_pre_hook(lambda _m, args: captured.append(args[0]))
        try:
            loss_vla, info = super().forward(batch, noise=noise, time=time)
        finally:
            hook.remove()
        return loss_vla, info, captured[-1]


def without_vlm_weights(policy_cls: type[P], config) -> P:
    """`policy_cls(config)` as lerobot builds it, parameter dtypes included, but without reading the VLM's weights:
    for a caller that loads a checkpoint holding every weight next (a pretrained SmolVLA, a resumed run).

    With `load_vlm_weights` lerobot loads the VLM in bfloat16 and builds the action expert from that VLM's
    config, so both hold bfloat16 parameters, except the expert's cross-attention key and value projections,
    which it replaces by new (float32) `nn.Linear`s. Without, the VLM's text model and the expert take the dtype
    its text config declares (SmolVLM2-500M's: bfloat16; phrvla.tiny's: float32), the rest is float32, as it is
    built here too. Buffers (the rotary frequencies) are float32 either way. `tests/test_lerobot_parity.py`
    compares each dtype with lerobot's build, both ways, for both kinds of text config.
    """
    load = config.load_vlm_weights
    config.load_vlm_weights = False
    try:
        policy = policy_cls(config)
    finally:
        config.load_vlm_weights = load  # the policy's own config: what it was built as, and saves
    if load:
        m = policy.model.vlm_with_expert
        every = m.self_attn_every_n_layers
        replaced = {
            id(p)
            for i, layer in enumerate(m.lm_expert.layers)
            if "cross" in m.attention_mode and not (every > 0 and i % every == 0)
            for proj in (layer.self_attn.k_proj, layer.self_attn.v_proj)
            for p in proj.parameters()
        }
        for p in [*m.vlm.parameters(), *m.lm_expert.parameters()]:
            if id(p) not in replaced:
                p.data = p.data.to(torch.bfloat16)
    return policy
