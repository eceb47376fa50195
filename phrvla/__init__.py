"""phrvla: Planning Horizon Reasoning for Vision-Language-Action models."""

__version__ = "0.1.0"

RANDOM_INIT_FLAG = "phrvla_random_init"  # config attribute that phrvla.tiny sets on untrained models
