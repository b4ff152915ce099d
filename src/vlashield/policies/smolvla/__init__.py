"""LeRobot's SmolVLA behind vla-shield's policy protocol (``pip install 'vla-shield[lerobot]'``).

Importing this package does not import lerobot; :class:`SmolVLAAdapter` and the offline builders
(:mod:`~vlashield.policies.smolvla.offline`) check for it (``imports.require_lerobot``) when called.
"""

from vlashield.policies.smolvla.imports import LEROBOT_RANGE, require_lerobot
from vlashield.policies.smolvla.offline import (
    BASE,
    TINY,
    OfflineSmolVLAConfig,
    build_tiny_smolvla,
    offline_smolvla,
)
from vlashield.policies.smolvla.policy_smolvla import PRETRAINED_LIBERO, SmolVLAAdapter, smolvla_sites

__all__ = [
    "BASE",
    "LEROBOT_RANGE",
    "PRETRAINED_LIBERO",
    "TINY",
    "OfflineSmolVLAConfig",
    "SmolVLAAdapter",
    "build_tiny_smolvla",
    "offline_smolvla",
    "require_lerobot",
    "smolvla_sites",
]
