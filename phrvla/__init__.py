"""phrvla: Planning Horizon Reasoning for Vision-Language-Action models."""

__version__ = "0.1.0"

RANDOM_INIT_FLAG = "phrvla_random_init"  # config attribute that phrvla.tiny sets on untrained models


def is_random_init(model_dir) -> bool:
    """Whether the model in directory `model_dir` was built untrained by phrvla.tiny (its config.json says so)."""
    import json
    from pathlib import Path

    config = Path(model_dir) / "config.json"
    return config.is_file() and bool(json.loads(config.read_text()).get(RANDOM_INIT_FLAG))
