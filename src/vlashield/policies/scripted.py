"""Meta-World's scripted experts behind the policy protocol (they read the privileged observation)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from vlashield.envs.tasks import get_task  # importing vlashield.envs picks the GL backend first

__all__ = ["ScriptedExpert"]


class ScriptedExpert:
    """The hand-written Meta-World policy for ``task``; stateless, so ``reset`` does nothing."""

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP  # after vlashield.envs chose the GL backend

        self.task = get_task(task)
        self._expert = ENV_POLICY_MAP[self.task.env_name]()

    def reset(self, seed: int | None = None) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Constant(s) may be too high": clipped anyway
            action = self._expert.get_action(obs["privileged"])
        return np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
