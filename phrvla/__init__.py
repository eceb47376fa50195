"""phrvla: Planning Horizon Reasoning for Vision-Language-Action models."""

__version__ = "0.1.0"
