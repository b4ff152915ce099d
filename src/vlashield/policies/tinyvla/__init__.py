"""TinyVLA: the embedded benchmark's SmolVLA-shaped policy (config / modeling / processor / policy)."""

from vlashield.policies.tinyvla.configuration_tinyvla import TinyVLAConfig
from vlashield.policies.tinyvla.modeling_tinyvla import TinyVLA
from vlashield.policies.tinyvla.policy_tinyvla import PRETRAINED_DIR, TinyVLAPolicy
from vlashield.policies.tinyvla.processor_tinyvla import TinyVLAProcessor

__all__ = ["PRETRAINED_DIR", "TinyVLA", "TinyVLAConfig", "TinyVLAPolicy", "TinyVLAProcessor"]
