"""The future head g_phi: action-token latents z_t -> predicted future latent targets.

A giant linear layer from z_t (C x E) to H x N x D outputs (e.g. 5 x 196 x 768 = 753k) would
dwarf the action expert. Instead, H x N query tokens, each the sum of a learned step embedding and
a learned token (patch) embedding (so (H + N) x w parameters, not H x N x w), cross-attend to the
projected action tokens, pass one MLP, and a single shared w -> D projection maps every query to
a latent. Parameters grow with w^2 and w x D, not with H x N x D.
"""

from __future__ import annotations

import torch
from torch import nn


class FutureHead(nn.Module):
    """Cross-attention decoder from action tokens to (H, N, D) future targets.

    Args:
        in_dim: E, width of the action-token latents z_t.
        horizon: H, supervised future steps.
        num_tokens: N, target tokens per step.
        out_dim: D, target latent width.
        width: w, width of queries and attention.
        num_heads: attention heads.
    """

    def __init__(self, *, in_dim: int, horizon: int, num_tokens: int, out_dim: int, width: int, num_heads: int):
        super().__init__()
        self.horizon, self.num_tokens, self.out_dim = horizon, num_tokens, out_dim
        self.in_proj = nn.Linear(in_dim, width)
        self.step_emb = nn.Parameter(torch.randn(horizon, 1, width) * 0.02)  # (H, 1, w)
        self.token_emb = nn.Parameter(torch.randn(1, num_tokens, width) * 0.02)  # (1, N, w)
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, num_heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))
        self.out = nn.Linear(width, out_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, C, E) -> predicted targets (B, H, N, D)."""
        b = z.shape[0]
        kv = self.norm_kv(self.in_proj(z))  # (B, C, w)
        q = (self.step_emb + self.token_emb).reshape(1, self.horizon * self.num_tokens, -1)  # (1, H*N, w)
        q = q.expand(b, -1, -1)
        x = q + self.attn(self.norm_q(q), kv, kv, need_weights=False)[0]  # (B, H*N, w)
        x = x + self.mlp(self.norm_mlp(x))
        return self.out(x).reshape(b, self.horizon, self.num_tokens, self.out_dim)  # (B, H, N, D)


def masked_mse(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, denominator: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean squared error over the valid steps only.

    Args:
        pred: (B, H, N, D) predictions.
        target: (B, H, N, D) targets (any values where invalid).
        mask: (B, H) bool, True where step h of sample b lies inside its episode.
        denominator: what the summed per-step errors are divided by; None: the number of valid steps.
            With W data-parallel processes the trainer passes (valid steps of the global batch) / W, so
            that the average of the processes' losses is the global batch's masked mean.

    Returns:
        Scalar: mean over valid (b, h) of the mean over (N, D) of the squared error; 0 if none is valid.
    """
    target = torch.where(mask[:, :, None, None], target, pred.detach())  # invalid steps carry no gradient
    se = (pred.float() - target.float()).pow(2).mean(dim=(2, 3))  # (B, H)
    m = mask.to(se.dtype)
    count = m.sum().clamp(min=1.0) if denominator is None else denominator
    return (se * m).sum() / count
