"""What an action is, per simulator: its size, where the hand's translation and the gripper's command
sit, and how far one unit of translation moves the hand in a control step. The shield builds its own
actions (hold still on a halt, back off on a retry) from this, whatever the policy's action size.

==============  ====  ===========  =======  ==============================================================
simulator       dim   translation  gripper  metres per unit and step
==============  ====  ===========  =======  ==============================================================
Meta-World      4     0, 1, 2      3        0.01 (its action_scale 1/100)
LIBERO          7     0, 1, 2      6        0.05 (robosuite OSC_POSE's output_max; 3-5: rotation)
==============  ====  ===========  =======  ==============================================================

The gripper command is -1 open, +1 closed in both. Every policy declares the space its actions are in
(TinyVLA's config, a SmolVLA checkpoint's ``vlashield.json``; none: a generic space that names no hand),
and every environment holds its own (``action_space``); nothing is read from an action's size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlashield.envs.tasks import is_libero

__all__ = [
    "ACTION_SPACES",
    "LIBERO_ACTIONS",
    "METAWORLD_ACTIONS",
    "ActionSpec",
    "named_action_space",
    "task_action_space",
]


@dataclass(frozen=True)
class ActionSpec:
    """Actions of ``dim`` numbers in [-1, 1]: the hand's translation at indices ``translation``
    (``metres_per_unit`` m per unit and control step), the gripper's command at ``gripper``; either None
    where the action space has none (a generic policy's)."""

    dim: int
    name: str = "generic"
    translation: tuple[int, int, int] | None = None
    gripper: int | None = None
    metres_per_unit: float = 0.0

    def gripper_command(self, last: np.ndarray | None) -> float:
        """The gripper's command in ``last`` (an action of this space), open (-1) before any action."""
        return -1.0 if last is None or self.gripper is None else float(last[self.gripper])

    def hold(self, last: np.ndarray | None) -> np.ndarray:
        """Stand still: no motion, the gripper's last command kept. Shape (dim,)."""
        return self.move(np.zeros(3), self.gripper_command(last)) if self.translation else np.zeros(self.dim)

    def move(self, gap_m: np.ndarray, gripper: float) -> np.ndarray:
        """Drive the hand by ``gap_m`` (3,) m, as far as one step goes (each axis clipped to [-1, 1]),
        with the gripper commanded ``gripper``. Shape (dim,)."""
        if self.translation is None:
            raise ValueError(f"this {self.dim}-d action space names no hand translation to move")
        action = np.zeros(self.dim)
        action[list(self.translation)] = np.clip(
            np.asarray(gap_m, dtype=np.float64) / self.metres_per_unit, -1, 1
        )
        if self.gripper is not None:
            action[self.gripper] = gripper
        return action


METAWORLD_ACTIONS = ActionSpec(4, "metaworld", translation=(0, 1, 2), gripper=3, metres_per_unit=0.01)
LIBERO_ACTIONS = ActionSpec(7, "libero", translation=(0, 1, 2), gripper=6, metres_per_unit=0.05)
ACTION_SPACES = {s.name: s for s in (METAWORLD_ACTIONS, LIBERO_ACTIONS)}


def task_action_space(task: str) -> ActionSpec:
    """The action space of the simulator ``task`` runs in."""
    return LIBERO_ACTIONS if is_libero(task) else METAWORLD_ACTIONS


def named_action_space(name: str, dim: int) -> ActionSpec:
    """The action space a policy declares by ``name`` (module doc; ``"generic"``: one of ``dim`` numbers
    that names no hand or gripper), checked against the policy's action size ``dim``."""
    if name == "generic":
        return ActionSpec(dim)
    if name not in ACTION_SPACES:
        raise ValueError(f"unknown action space {name!r}; valid: generic, {', '.join(ACTION_SPACES)}")
    if ACTION_SPACES[name].dim != dim:
        raise ValueError(f"the {name} action space has {ACTION_SPACES[name].dim}-d actions, not {dim}-d")
    return ACTION_SPACES[name]
