"""A policy behind the view rectifier alone: no risk head, no gate, no other remedy. What the rectifier does
for a policy by itself (the probes that chose its settings, benchmarks/view_probes.py, run it this way); in
a shield the same :meth:`ViewRectifier.observe` runs before the monitor (``ShieldConfig.view``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from vlashield.policies.base import SitePolicy
from vlashield.rectification.view import ViewEpisode, ViewRectifier, ViewStep

__all__ = ["RectifiedPolicy"]


class RectifiedPolicy:
    """``select_action(obs)``: ``policy``'s action on ``obs`` as ``rectifier`` restores it. ``trace[t]`` is
    what the rectifier did at step t (:class:`ViewStep`)."""

    def __init__(self, policy: SitePolicy, rectifier: ViewRectifier):
        self.policy, self.rectifier = policy, rectifier
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self.episode = ViewEpisode()
        self.trace: list[ViewStep] = []

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        seen, step = self.rectifier.observe(obs, self.episode, not self.policy.queued)
        self.trace.append(step)
        return self.policy.select_action(seen)

    @property
    def rectified(self) -> bool:
        """Did the rectifier restore any image this episode?"""
        return bool(self.episode.fixes)
