"""Loading a pretrained SmolVLA checkpoint whole: no weight may be left at its random initialisation."""

from __future__ import annotations

from pathlib import Path

from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from phrvla.errors import PhrvlaError, listed

WEIGHTS = "model.safetensors"  # lerobot's SAFETENSORS_SINGLE_FILE


def load_smolvla(path: str | Path, config: SmolVLAConfig) -> SmolVLAPolicy:
    """`SmolVLAPolicy.from_pretrained(path, config=config)`, refusing a checkpoint that lacks weights.

    lerobot loads with `strict=False` and only logs the missing keys, so those tensors keep their initial (random)
    initialisation; here they stop the run. Extra tensors in the file (e.g. an older lerobot's normalisation
    buffers) are ignored, as lerobot ignores them. Resolves `path` as lerobot does: a directory, else a hub id.
    """
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import HfHubHTTPError
    from safetensors.torch import load_model

    policy = SmolVLAPolicy(config)
    file = Path(path) / WEIGHTS
    if not Path(path).is_dir():
        try:
            file = hf_hub_download(repo_id=str(path), filename=WEIGHTS)
        except HfHubHTTPError as e:  # as lerobot words it
            raise FileNotFoundError(f"{WEIGHTS} not found on the Hugging Face Hub in {path}") from e
    from safetensors import SafetensorError

    try:
        missing, _ = load_model(policy, str(file), strict=False, device=config.device)
    except SafetensorError as e:  # this file itself (a VLM's own damaged weights fail in building the policy above)
        raise PhrvlaError(f"{file} is damaged ({str(e)[:160]}); copy the checkpoint whole again") from e
    if missing:
        initial = "random, or the base VLM's own" if config.load_vlm_weights else "random"
        raise PhrvlaError(
            f"{file} lacks {len(missing)} of the policy's tensors ({listed(sorted(missing), 3)}), which would keep "
            f"their initial values ({initial}); point at a complete SmolVLA checkpoint (lerobot's save_pretrained "
            "writes one)"
        )
    return policy.to(config.device).eval()
