"""The future head g_phi: action-token latents z_t -> predicted future latent targets.

A giant linear layer from z_t (C x E) to H x N x D outputs (e.g. 5 x 196 x 768 = 753k) would
dwarf the action expert. Instead, H x N learned queries, each the sum of a step embedding and a
token (patch) embedding (so (H + N) x w parameters, not H x N x w), attend to keys and values
projected from the action tokens, pass one residual MLP, and a single shared w -> D projection maps
every query to a latent. Parameters grow with w^2 and w x D, not with H x N x D.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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
        if width % num_heads:
            raise ValueError(f"width ({width}) must be a multiple of num_heads ({num_heads})")
        self.horizon, self.num_tokens, self.out_dim, self.num_heads = horizon, num_tokens, out_dim, num_heads
        self.step_emb = nn.Parameter(torch.randn(horizon, 1, width) * 0.02)  # (H, 1, w)
        self.token_emb = nn.Parameter(torch.randn(1, num_tokens, width) * 0.02)  # (1, N, w)
        self.kv_proj = nn.Linear(in_dim, 2 * width)  # keys and values straight from z_t (already normed by SmolVLA)
        self.attn_out = nn.Linear(width, width)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width))
        self.out = nn.Linear(width, out_dim)
        nn.init.zeros_(self.out.weight)  # the first prediction is 0, the trivial "no change" predictor (R² = 0)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, C, E) -> predicted targets (B, H, N, D)."""
        b, c, _ = z.shape
        q0 = (self.step_emb + self.token_emb).reshape(1, self.horizon * self.num_tokens, -1)  # (1, L, w), L = H*N
        _, length, width = q0.shape
        heads, head_dim = self.num_heads, width // self.num_heads
        q = q0.view(1, length, heads, head_dim).transpose(1, 2)  # (1, h, L, w/h): the same for every sample
        k, v = self.kv_proj(z).view(b, c, 2, heads, head_dim).permute(2, 0, 3, 1, 4)  # 2 x (B, h, C, w/h)
        # softmax attention over the C action tokens, scores laid out (C, L): torch's CPU softmax over a short
        # last dim is ~20x slower than over a leading one, and its flash attention kernel as slow (measured)
        att = (k * head_dim**-0.5) @ q.transpose(-2, -1)  # (B, h, C, L)
        a = att.softmax(dim=-2).transpose(-2, -1) @ v  # (B, h, L, w/h)
        x = q0 + self.attn_out(a.transpose(1, 2).reshape(b, length, width))  # (B, L, w)
        x = x + self.mlp(self.norm_mlp(x))
        return self.out(x).view(b, self.horizon, self.num_tokens, self.out_dim)  # (B, H, N, D)


def default_head_width(expert_width: int, num_heads: int) -> int:
    """A sixth of the action expert's width, rounded up to a multiple of 4 x num_heads: 128 for SmolVLA's expert
    (720), 16 for the tiny test policies (48), so the head stays a small fraction of the expert at every size."""
    multiple = 4 * num_heads
    return -(-(expert_width // 6) // multiple) * multiple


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
    pred = pred.float()  # (B, H, N, D); a no-op in float32, the loss of bf16 autocast predictions in float32
    # invalid steps take the prediction itself as target: a squared error of exactly 0 and no gradient (whatever the
    # target holds there, NaN included); one fused mse_loss instead of sub, pow, mean and their backward passes
    target = torch.where(mask[:, :, None, None], target.float(), pred.detach())
    count = mask.sum().clamp(min=1) if denominator is None else denominator
    return F.mse_loss(pred, target, reduction="sum") / (count * (pred.shape[2] * pred.shape[3]))
