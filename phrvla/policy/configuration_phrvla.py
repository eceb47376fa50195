"""`PHRVLAConfig`: SmolVLA's config plus the fields of the PHR future-latent supervision."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from phrvla.policy.future_head import default_head_width

GRANULARITIES = ("patch", "mean")
TARGET_TYPES = ("dynamics", "absolute")
ATTENTION_MODES = ("cross_attn", "self_attn")  # SmolVLA's two (lerobot: self-attention for any name without "cross")


@PreTrainedConfig.register_subclass("phrvla")
@dataclass
class PHRVLAConfig(SmolVLAConfig):
    """SmolVLA trained with L = L_VLA + lambda_align * MSE(g(z_t), y) (the paper's reference camera, granularity,
    target and lambda by default; its horizon is the whole chunk, the default H = 5 its first steps).

    The target y has shape (H, N, D): H = `target_horizon` supervised future steps, N tokens per step
    (P patches per camera for "patch", 1 per camera for "mean", cameras concatenated for multicam),
    D = the encoder's latent width.
    """

    target_cameras: tuple[str, ...] = ("observation.images.wrist",)  # store cameras; several = multicam
    target_granularity: str = "patch"  # "patch" (P tokens per camera) or "mean" (1 token per camera)
    target_type: str = "dynamics"  # "dynamics": s[t+k*S] - s[t+(k-1)*S]; "absolute": s[t+k*S]
    lambda_align: float = 0.02  # weight of the alignment MSE; 0 trains plain SmolVLA
    target_horizon: int = 5  # H: supervised future steps, k = 1..H
    target_stride: int = 1  # S: frames between supervised steps; H * S <= chunk_size
    target_num_patches: int = 196  # P of the target store's encoder (1 is used for "mean")
    target_dim: int = 768  # D of the target store's encoder
    head_width: int | None = None  # the future head's width; None: a sixth of the action expert's (128 for SmolVLA)
    head_num_heads: int = 4  # attention heads of the future head

    def __post_init__(self):
        super().__post_init__()
        if self.target_granularity not in GRANULARITIES:
            raise ValueError(f"target_granularity must be one of {GRANULARITIES}, got {self.target_granularity!r}")
        if self.target_type not in TARGET_TYPES:
            raise ValueError(f"target_type must be one of {TARGET_TYPES}, got {self.target_type!r}")
        if not self.target_cameras:
            raise ValueError("target_cameras must name at least one camera of the target store")
        if not 0 <= self.lambda_align < float("inf"):  # NaN included
            raise ValueError(f"lambda_align must be a finite number >= 0, got {self.lambda_align}")
        if self.target_horizon <= 0 or self.target_stride <= 0:
            raise ValueError("target_horizon and target_stride must be positive")
        if self.target_horizon * self.target_stride > self.chunk_size:
            raise ValueError(
                f"horizon x stride = {self.target_horizon * self.target_stride} frames is longer than the action "
                f"chunk ({self.chunk_size}); lower --horizon or --stride"
            )
        if self.lambda_align > 0 and self.compile_model:
            # measured: a compiled forward reused from a graph traced without the hook never calls it
            raise ValueError(
                "compile_model compiles SmolVLA's training forward, and the future head reads z_t there through a "
                "hook that torch.compile does not reliably keep; set compile_model=false (or --lambda 0 for plain "
                "SmolVLA)"
            )
        if self.head_num_heads <= 0 or (self.head_width is not None and self.head_width <= 0):
            raise ValueError(
                f"head_width and head_num_heads must be positive, got {self.head_width}, {self.head_num_heads}"
            )
        if self.n_action_steps <= 0:
            raise ValueError(f"n_action_steps must be positive, got {self.n_action_steps}")
        self._check_optimizer()
        if self.head_width is not None and self.head_width % self.head_num_heads:
            raise ValueError(f"head_width ({self.head_width}) must be a multiple of head_num_heads")

    def _check_optimizer(self) -> None:
        """What torch's AdamW and lerobot's schedule would refuse only once the whole run is built (or not at all),
        refused with the config."""
        finite = lambda v: isinstance(v, int | float) and math.isfinite(v)  # noqa: E731
        if not (finite(self.optimizer_lr) and self.optimizer_lr > 0):
            raise ValueError(f"optimizer_lr must be a finite number > 0, got {self.optimizer_lr}")
        betas = tuple(self.optimizer_betas)
        if len(betas) != 2 or not all(finite(b) and 0 <= b < 1 for b in betas):
            raise ValueError(f"optimizer_betas must be two numbers in [0, 1), got {list(betas)}")
        for name in ("optimizer_eps", "optimizer_weight_decay"):
            if not (finite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)}")
        if not (finite(self.optimizer_grad_clip_norm) and self.optimizer_grad_clip_norm >= 0):  # 0: no clipping
            raise ValueError(
                f"optimizer_grad_clip_norm must be a finite number >= 0 (0: no clipping), got "
                f"{self.optimizer_grad_clip_norm}"
            )
        # lerobot's cosine schedule divides by the decay steps (a ZeroDivisionError at the first step)
        if not (isinstance(self.scheduler_decay_steps, int) and self.scheduler_decay_steps > 0):
            raise ValueError(f"scheduler_decay_steps must be a positive integer, got {self.scheduler_decay_steps}")
        if not (isinstance(self.scheduler_warmup_steps, int) and self.scheduler_warmup_steps >= 0):
            raise ValueError(f"scheduler_warmup_steps must be an integer >= 0, got {self.scheduler_warmup_steps}")
        if not (finite(self.scheduler_decay_lr) and self.scheduler_decay_lr >= 0):
            raise ValueError(f"scheduler_decay_lr must be a finite number >= 0, got {self.scheduler_decay_lr}")
        if self.attention_mode not in ATTENTION_MODES:  # lerobot takes any name without "cross" as self_attn
            raise ValueError(f"attention_mode must be one of {', '.join(ATTENTION_MODES)}, got {self.attention_mode!r}")

    def resolve_head_width(self, expert_width: int) -> None:
        """An unset `head_width` of a run with a head becomes `default_head_width` of the action expert's width (what
        the policy builds, and its saved config records)."""
        if self.lambda_align > 0 and self.head_width is None:
            self.head_width = default_head_width(expert_width, self.head_num_heads)

    @property
    def target_tokens(self) -> int:
        """N: target tokens per supervised step."""
        per_camera = self.target_num_patches if self.target_granularity == "patch" else 1
        return per_camera * len(self.target_cameras)

    @property
    def target_offsets(self) -> list[int]:
        """Frame offsets of the supervised steps: S, 2S, ..., HS."""
        return [k * self.target_stride for k in range(1, self.target_horizon + 1)]
