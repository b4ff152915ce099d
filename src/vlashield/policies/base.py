"""The policy protocol a rollout loop talks to (LeRobot-style ``reset`` / ``select_action``).

The policy issue extends this with named read/write *sites*; a rollout only needs these two methods.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Policy"]


@runtime_checkable
class Policy(Protocol):
    """Maps an observation dict (see ``MetaWorldTaskEnv``) to one (4,) action in [-1, 1]."""

    def reset(self) -> None:
        """Clear per-episode state (action queues, caches)."""

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """The action for this control step, shape (4,)."""
