"""What every perturbation is built on: its :class:`Schedule`, the :class:`Perturbation` base with its
hooks, the two causal stages and the rule every random draw follows.

Determinism: every random draw is a pure function of (episode seed, perturbation name, step index), via
``numpy.random.default_rng([seed, crc32(name), step])`` (:meth:`Perturbation.rng`); once-per-episode draws
use the index ``EPISODE_DRAW``, which no step reaches. The taxonomy itself:
:mod:`vlashield.envs.perturbations` (Table 1) and :mod:`vlashield.envs.corruptions` (the corruption suite).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from vlashield.envs.metaworld_env import MetaWorldTaskEnv

__all__ = ["ACTION_EXPERT", "CONTINUOUS", "EPISODE_DRAW", "VISION_UPSTREAM", "Perturbation", "Schedule"]

ACTION_EXPERT = "action_expert"
VISION_UPSTREAM = "vision_upstream"
EPISODE_DRAW = 2**32 - 1  # rng index of once-per-episode draws (never a step index)


@dataclass(frozen=True)
class Schedule:
    """Active at steps ``start <= t < stop`` with ``(t - start) % period < on``.

    ``period=1, on=1`` is continuous; ``stop`` is the cutoff after which the perturbation is off for good
    (so that recovery examples exist); ``None`` means until the end of the episode.
    """

    start: int = 0
    stop: int | None = None
    period: int = 1
    on: int = 1

    def __post_init__(self) -> None:
        if self.start < 0:
            raise ValueError(f"schedule start must be >= 0, got {self.start}")
        if self.stop is not None and self.stop <= self.start:
            raise ValueError(f"schedule stop ({self.stop}) must be after start ({self.start})")
        if self.period < 1 or not 1 <= self.on <= self.period:
            raise ValueError(
                f"schedule needs period >= 1 and 1 <= on <= period, got {self.period}, {self.on}"
            )

    def __str__(self) -> str:
        pattern = "every step" if self.period == 1 else f"{self.on} of every {self.period} steps"
        span = f"from step {self.start}" + (f" until {self.stop}" if self.stop is not None else "")
        return f"{pattern}, {span}"

    def active(self, t: int) -> bool:
        if t < self.start or (self.stop is not None and t >= self.stop):
            return False
        return (t - self.start) % self.period < self.on

    def check_horizon(self, max_steps: int) -> None:
        if self.start >= max_steps or (self.stop is not None and self.stop > max_steps):
            raise ValueError(
                f"schedule {self} reaches beyond the episode horizon of {max_steps} steps; "
                f"choose a cutoff <= {max_steps}"
            )


CONTINUOUS = Schedule()


@dataclass
class Perturbation:
    """Base class: identity on everything. Subclasses override the one hook they perturb."""

    strength: float = 0.0
    schedule: Schedule = CONTINUOUS
    name: str = ""
    family: ClassVar[str] = "nominal"
    stage: ClassVar[str | None] = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.strength) or self.strength < 0:
            raise ValueError(
                f"{type(self).__name__} strength must be a finite number >= 0, got {self.strength}"
            )
        self.name = self.name or f"{self.family}/custom"

    def rng(self, seed: int, index: int) -> np.random.Generator:
        return np.random.default_rng([seed, zlib.crc32(self.name.encode()), index])

    def active(self, t: int) -> bool:
        return self.strength > 0 and self.schedule.active(t)

    # Hooks, each called by PerturbedEnv only while active (index as in the module docstring).
    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        """Per-episode draws (e.g. the camera's orbit direction), from the seed alone:
        ``PerturbedEnv.restore`` redraws them, so they must not depend on anything else."""

    def action(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return action

    def physics(self, env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
        """Edit the simulator state after a control step."""

    def camera(self, env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
        """Edit camera poses before an observation is rendered (they are restored otherwise)."""

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return image

    def proprio(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Edit the proprioceptive state the policy reads (``obs["state"]``); the simulator and the
        privileged observation stay true."""
        return state
