"""Scripted experts behind the policy protocol; they read the privileged observation, never pixels.

* :class:`ScriptedExpert`: Meta-World's hand-written policy for a task (stateless).
* :class:`LiberoBowlExpert`: a pick-and-place script for the LIBERO tasks that put a bowl on something,
  so the LIBERO pipeline has demonstrations offline (LIBERO's own are hub datasets).
* :func:`scripted_expert`: the expert for a task name, either kind.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from vlashield.envs.tasks import canonical_task, get_task  # importing vlashield.envs picks the GL backend

__all__ = [
    "LIBERO_BOWL_TASKS",
    "LiberoBowlExpert",
    "ScriptedExpert",
    "has_scripted_expert",
    "scripted_expert",
]


class ScriptedExpert:
    """The hand-written Meta-World policy for ``task``; stateless, so ``reset`` does nothing."""

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP  # after vlashield.envs chose the GL backend

        self.task = get_task(task)
        policy_class: Any = ENV_POLICY_MAP[self.task.env_name]  # metaworld's own policy for the task
        self._expert = policy_class()

    def reset(self, seed: int | None = None) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Constant(s) may be too high": clipped anyway
            action = self._expert.get_action(obs["privileged"])
        return np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)


# LIBERO tasks whose goal puts LIBERO's black bowl where the Panda reaches it with its gripper pointing
# down: the ones this expert solves (its success per task and the tasks left out: docs/benchmark.md).
LIBERO_BOWL_TASKS: tuple[str, ...] = (
    "libero_goal/1",
    "libero_goal/4",
    *(f"libero_spatial/{i}" for i in (0, 1, 2, 3, 5, 7, 8)),
)


class LiberoBowlExpert:
    """Pick the goal's bowl by its rim and set it on the goal's target, in LIBERO's OSC deltas.

    Reads ``obs["privileged"]`` (9,) = end effector, bowl, target positions (m; LiberoTaskEnv). Phases:
    above the rim point -> down to it (gripper open) -> close -> lift -> over the target, keeping the
    bowl's offset in the hand -> down until the bowl sits just above the target -> open -> up. The rim
    point lies ``RIM`` m on the bowl's -y side, where the rim's wall faces the fingers' closing axis.
    Stateful (phase, the held bowl's offset): ``reset`` starts a new episode.
    """

    RIM = 0.047  # m, the rim's radius of LIBERO's akita black bowl
    GRASP_HEIGHT = 0.042  # m, grip site above the bowl's base at the grasp
    GAIN = 80.0  # action per metre of error (1.0 = the controller's 5 cm per step), clipped to [-1, 1]

    def __init__(self, task: str):
        self.task = canonical_task(task)
        if self.task not in LIBERO_BOWL_TASKS:
            raise ValueError(
                f"LiberoBowlExpert scripts {', '.join(LIBERO_BOWL_TASKS)}; {self.task!r} is not one of them"
            )
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.phase, self.waited = 0, 0
        self.hold = np.array([0.0, -self.RIM])  # end effector minus bowl, xy (m), re-measured once lifted

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        privileged = np.asarray(obs["privileged"], dtype=np.float64)
        eef, bowl, target = privileged[:3], privileged[3:6], privileged[6:9]
        if self.phase == 3:  # lifting: measure where the bowl sits in the hand
            self.hold = eef[:2] - bowl[:2]
        carry_z = target[2] + 0.18  # the carrying height (m); the target does not move
        rim = bowl[:2] + self.hold
        over = target[:2] + self.hold
        # (end effector's goal or None: wait, gripper -1 open / +1 closed, tolerance m or steps to wait)
        plan = (
            (np.r_[rim, bowl[2] + 0.15], -1.0, 0.01),
            (np.r_[rim, bowl[2] + self.GRASP_HEIGHT], -1.0, 0.01),
            (None, 1.0, 10),
            (np.r_[eef[:2], carry_z], 1.0, 0.02),
            (np.r_[over, carry_z], 1.0, 0.01),
            (np.r_[over, target[2] + 0.06], 1.0, 0.015),
            (None, -1.0, 8),
            (np.r_[eef[:2], carry_z], -1.0, 0.0),
        )
        goal, gripper, tolerance = plan[min(self.phase, len(plan) - 1)]
        action = np.zeros(7)
        action[6] = gripper
        if goal is None:
            self.waited += 1
            done = self.waited >= tolerance
        else:
            error = goal - eef
            action[:3] = np.clip(self.GAIN * error, -1.0, 1.0)
            done = bool(np.linalg.norm(error) < tolerance or (self.phase == 5 and bowl[2] < target[2] + 0.02))
        if done:
            self.phase, self.waited = self.phase + 1, 0
        return action


def has_scripted_expert(task: str) -> bool:
    """Does :func:`scripted_expert` have one for ``task``? Every Meta-World task, LIBERO's bowl tasks."""
    from vlashield.envs.tasks import is_libero

    return not is_libero(task) or canonical_task(task) in LIBERO_BOWL_TASKS


def scripted_expert(task: str) -> ScriptedExpert | LiberoBowlExpert:
    """The scripted expert of a Meta-World task or of a LIBERO bowl task (:data:`LIBERO_BOWL_TASKS`)."""
    from vlashield.envs.tasks import is_libero

    return LiberoBowlExpert(task) if is_libero(task) else ScriptedExpert(task)
