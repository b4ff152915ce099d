"""Action-expert-domain perturbations past Table 1: where failures are frequent and a controller that reads
the true state can still recover, so that a correction acting in the action expert has room to rescue.

===============  ===========================================================  ==========================
family           edits                                                        strength (unit)
===============  ===========================================================  ==========================
``state_bias``   the hand position the policy reads (``obs["state"][:3]``)    offset norm (m)
                 offset by a fixed vector, its direction drawn per episode
``state_noise``  the hand position the policy reads, + N(0, s^2) per axis,    std (m)
                 new every step
``grasp_slip``   the gripper command forced open (a slip that drops what it   steps forced open
                 holds) from a step drawn per episode in [30, 80)
===============  ===========================================================  ==========================

The state the policy reads enters only the action expert (TinyVLA's and SmolVLA's state token), so the
two state families are action-expert-domain by construction; the simulator and the privileged
observation the scripted expert reads stay true. A slip acts on the executed action, as action noise
does. Bursts of strong action noise that end (``action_noise/burst20``) are a schedule of Table 1's
action noise, in :data:`vlashield.envs.perturbations.ACTION_DOMAIN_VARIANTS`. Draws follow the rule of
:mod:`vlashield.envs.perturbation_base` (seed, variant name, step).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from vlashield.envs.perturbation_base import ACTION_EXPERT, EPISODE_DRAW, Perturbation

if TYPE_CHECKING:
    from vlashield.envs.metaworld_env import MetaWorldTaskEnv

__all__ = ["ACTION_DOMAIN", "GraspSlip", "StateBias", "StateNoise"]

SLIP_WINDOW = (30, 80)  # steps the slip's onset is drawn from: after a grasp, before most tasks end


@dataclass
class StateBias(Perturbation):
    """The hand position the policy reads offset by ``strength`` metres in a direction drawn per episode."""

    family: ClassVar[str] = "state_bias"
    stage: ClassVar[str | None] = ACTION_EXPERT
    _offset: np.ndarray = field(default_factory=lambda: np.zeros(3), init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        direction = self.rng(seed, EPISODE_DRAW).normal(size=3)
        self._offset = direction / np.linalg.norm(direction) * self.strength

    def proprio(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.concatenate([state[:3] + self._offset, state[3:]]).astype(state.dtype)


@dataclass
class StateNoise(Perturbation):
    """Gaussian noise of std ``strength`` metres on each axis of the hand position the policy reads."""

    family: ClassVar[str] = "state_noise"
    stage: ClassVar[str | None] = ACTION_EXPERT

    def proprio(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        noisy = state[:3] + rng.normal(0.0, self.strength, size=3)
        return np.concatenate([noisy, state[3:]]).astype(state.dtype)


@dataclass
class GraspSlip(Perturbation):
    """The gripper command forced open (-1) for ``strength`` steps from a step drawn per episode in
    :data:`SLIP_WINDOW`."""

    family: ClassVar[str] = "grasp_slip"
    stage: ClassVar[str | None] = ACTION_EXPERT
    _onset: int = field(default=0, init=False, repr=False)
    _gripper: int = field(default=0, init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        self._onset = int(self.rng(seed, EPISODE_DRAW).integers(*SLIP_WINDOW))
        if env.action_space.gripper is None:
            raise ValueError(f"a grasp slip needs a gripper; {env.action_space.name} actions have none")
        self._gripper = env.action_space.gripper  # the simulator's own gripper index

    def active(self, t: int) -> bool:
        return super().active(t) and self._onset <= t < self._onset + round(self.strength)

    def action(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        slipped = np.array(action, dtype=np.float64)
        slipped[self._gripper] = -1.0
        return slipped


ACTION_DOMAIN: dict[str, type[Perturbation]] = {
    c.family: c for c in (StateBias, StateNoise, GraspSlip)
}  # fmt: skip
