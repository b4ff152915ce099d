"""The behavioural classes whose states the conceptors describe, as step masks over a split.

``success`` and ``recovery`` are every step of the episodes of that behaviour (never perturbed and
succeeded; perturbed and succeeded); ``failure`` and ``type.<f>`` are the steps of failed episodes (of
type f) within H of their failure point and not after it (y = 1, t <= t_f): the states heading into
failure that a correction could still act on. A class needs ``MIN_STEPS`` steps for a conceptor.
"""

from __future__ import annotations

import numpy as np

from vlashield.risk.data import StepData
from vlashield.rollout.labels import FAILURE_TYPES

__all__ = ["MIN_STEPS", "class_masks"]

MIN_STEPS = 10


def class_masks(data: StepData) -> dict[str, np.ndarray]:
    """(N,) boolean step masks of the conceptor classes (module doc), in a fixed order."""
    behaviour = data.per_step("behaviour")
    t_f = data.per_step("t_f")
    heading = (data.y == 1) & (t_f >= 0) & (data.step <= t_f)
    masks = {"success": behaviour == "success", "recovery": behaviour == "recovery", "failure": heading}
    for code, name in enumerate(FAILURE_TYPES):
        if name != "none":
            masks[f"type.{name}"] = heading & (data.failure_type == code)
    return masks
