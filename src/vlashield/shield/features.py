"""What a value-of-intervention gate can read at a state: the shield's own signals, nothing privileged.

:func:`state_features` is called between two control steps (after step t-1, before step t), where a gate
entry would act, and returns one flat dict of floats:

=====================  ===================================================================================
``p``                  calibrated risk p_{t-1} (the latest reading)
``ttf``                predicted steps to failure
``slope``              (p_{t-1} - p_{t-1-k}) / k over the last k <= ``SLOPE_STEPS`` steps (0 at the start)
``post.<type>``        the correction conditioner's failure-type posterior given z (absent without one)
``residual_change``    max |corrected chunk - base chunk| over the chunk, same noise (NaN without a
                       correction): how much the residual would change what the policy does
``resample_spread``    mean over candidates i >= 1 of max |chunk_i - chunk_0| of ``num_samples`` candidate
                       chunks (the resample actuator's), NaN for ``num_samples`` < 2
=====================  ===================================================================================

The policy's and shield's state are left as they were (the chunks use this step's keyed noise).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SLOPE_STEPS", "state_features"]

SLOPE_STEPS = 5


def state_features(shield: Any, obs: dict[str, Any], num_samples: int = 4) -> dict[str, float]:
    """The features (module doc) of ``shield`` at ``obs``, the observation of the step about to be taken."""
    reading = shield.monitor.reading
    if reading is None:
        raise RuntimeError("no risk reading yet: features need at least one step taken since reset")
    risks = shield.risks
    k = min(SLOPE_STEPS, len(risks) - 1)
    out = {
        "p": float(reading.p),
        "ttf": float(reading.ttf),
        "slope": (risks[-1] - risks[-1 - k]) / k if k > 0 else 0.0,
    }
    policy = shield.policy
    saved = policy.get_state()
    try:
        chunks = policy.predict_action_chunk(obs, max(num_samples, 1))
        out["resample_spread"] = (
            float(np.mean([np.abs(c - chunks[0]).max() for c in chunks[1:]])) if num_samples > 1 else np.nan
        )
        out["residual_change"] = np.nan
        if shield.correction is not None:
            out |= {f"post.{t}": v for t, v in shield.correction.type_posterior(reading.z).items()}
            out["residual_change"] = shield.residual_change(obs, chunks[0])
    finally:
        policy.set_state(saved)
    return out
