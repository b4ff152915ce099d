"""What the shield does while recovery mode is active (each switchable, recorded per step).

=============  ===============================================================================================
``residual``   alpha * U_k f_theta(z_t, c) added at the correction site to every new chunk (the queue is
               flushed on entry, so the correction acts on the next step)
``replan``     re-query the policy every control step instead of every chunk
``resample``   draw ``num_samples`` candidate chunks (one prefix pass) and act on the one whose own
               activations the risk head scores lowest; candidate 0 is the chunk the policy would act on
``retry``      back off to the most recent low-risk state (reverse the recent hand motion, opening the
               gripper first when the predicted failure type is a grasp failure), then let the policy try
               again; ``retry_budget`` retries per episode
``halt``       stop and hand over: hold the gripper's last command; the episode ends as a safe stop (not a
               success)
``handover``   a diagnostic ceiling: from the first trigger on, the fallback controller (the task's scripted
               expert here) drives; never counted as the shield's own success
=============  ===============================================================================================

``residual``, ``replan`` and ``resample`` combine; ``retry``, ``halt`` and ``handover`` act alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlashield.envs.actions import ActionSpec

__all__ = ["ACTUATORS", "GRASP_FAILURES", "ActuatorConfig", "RetryMotion"]

ACTUATORS = ("residual", "replan", "resample", "retry", "halt", "handover")
COMBINABLE = {"residual", "replan", "resample"}
GRASP_FAILURES = ("grasp_misalignment", "grasp_imprecision")


@dataclass
class ActuatorConfig:
    actuators: tuple[str, ...] = ("residual",)
    alpha: float = 1.0  # residual scale
    role: str = "conceptor"  # which trained flow the residual samples
    num_samples: int = 4  # resample: candidate chunks per new chunk
    retry_budget: int = 2  # retries per episode
    retry_steps: int = 15  # most control steps of one back-off motion
    retry_lookback: int = 40  # steps searched back for a low-risk state
    retry_tolerance_m: float = 0.01  # the back-off ends within this distance of the target
    seed: int = 0  # keys the flow's noise with (episode seed, step)

    def validate(self, choice: bool = False) -> None:
        """``choice``: the actuators are alternatives (a value gate engages one at a time), not combined."""
        names = set(self.actuators)
        unknown = sorted(names - set(ACTUATORS))
        if unknown or not names:
            raise ValueError(f"unknown or no actuators {unknown}; valid: {ACTUATORS}")
        if not choice and len(names) > 1 and not names <= COMBINABLE:
            raise ValueError(f"only {sorted(COMBINABLE)} combine; got {sorted(names)}")
        if self.alpha < 0 or self.num_samples < 1 or self.retry_budget < 0 or self.retry_steps < 1:
            raise ValueError("alpha >= 0, num_samples >= 1, retry_budget >= 0 and retry_steps >= 1 required")

    def uses(self, name: str) -> bool:
        return name in self.actuators

    def remedies(self) -> bool:
        """Whether recovery mode changes how the policy itself is asked (residual, replan, resample)."""
        return bool(set(self.actuators) & COMBINABLE)


class RetryMotion:
    """One back-off: drive the hand to ``target`` (3,) m, gripper open or held, for at most ``steps``, in
    the policy's action space ``actions``."""

    def __init__(
        self, target: np.ndarray, gripper: float, steps: int, tolerance_m: float, actions: ActionSpec
    ):
        self.target, self.gripper, self.left, self.tolerance = np.asarray(target), gripper, steps, tolerance_m
        self.actions = actions

    @classmethod
    def plan(
        cls,
        states: list[np.ndarray],
        risks: list[float],
        delta_low: float,
        last_gripper: float,
        grasp_failure: bool,
        cfg: ActuatorConfig,
        actions: ActionSpec,
    ) -> RetryMotion:
        """Target the hand position of the most recent step within the lookback whose risk was below
        ``delta_low`` (the oldest step of the lookback if none was); open the gripper (-1) for a predicted
        grasp failure, else hold its last command."""
        first = max(0, len(states) - cfg.retry_lookback)
        low = [t for t in range(first, len(risks)) if risks[t] < delta_low]
        target = states[low[-1] if low else first][:3]
        gripper = -1.0 if grasp_failure else last_gripper
        return cls(target, gripper, cfg.retry_steps, cfg.retry_tolerance_m, actions)

    def action(self, obs: dict[str, Any]) -> np.ndarray | None:
        """The next back-off action (the action space's dim,), or None when the motion is over."""
        gap = self.target - np.asarray(obs["state"][:3], dtype=np.float64)
        if self.left <= 0 or np.linalg.norm(gap) < self.tolerance:
            return None
        self.left -= 1
        return self.actions.move(gap, self.gripper)
