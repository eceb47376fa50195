"""The PHR-VLA policy: SmolVLA plus a training-only future head (lerobot's policy layout)."""

from phrvla.policy.configuration_phrvla import PHRVLAConfig
from phrvla.policy.modeling_phrvla import PHRVLAPolicy

__all__ = ["PHRVLAConfig", "PHRVLAPolicy"]
