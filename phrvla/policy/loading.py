"""Loading a pretrained SmolVLA checkpoint whole: no weight may be left at its random initialisation."""

from __future__ import annotations

from pathlib import Path

from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from phrvla.errors import PhrvlaError, listed

WEIGHTS = "model.safetensors"  # lerobot's SAFETENSORS_SINGLE_FILE


def load_smolvla(path: str | Path, config: SmolVLAConfig) -> SmolVLAPolicy:
    """`SmolVLAPolicy.from_pretrained(path, config=config)`, refusing a checkpoint that lacks weights.

    lerobot loads with `strict=False` and only logs the missing keys, so those tensors keep their random
    initialisation; here they stop the run. Extra tensors in the file (e.g. an older lerobot's normalisation
    buffers) are ignored, as lerobot ignores them. Resolves `path` as lerobot does: a directory, else a hub id.
    """
    from huggingface_hub import hf_hub_download
    from safetensors.torch import load_model

    policy = SmolVLAPolicy(config)
    local = Path(path)
    file = local / WEIGHTS if local.is_dir() else hf_hub_download(repo_id=str(path), filename=WEIGHTS)
    missing, _ = load_model(policy, str(file), strict=False, device=config.device)
    if missing:
        raise PhrvlaError(
            f"{file} lacks {len(missing)} of the policy's tensors ({listed(sorted(missing), 3)}), which would stay "
            "randomly initialised; point at a complete SmolVLA checkpoint (lerobot's save_pretrained writes one)"
        )
    return policy.to(config.device).eval()
