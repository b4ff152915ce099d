"""Early stopping: the one epoch loop of every fitted head (the risk heads, the SAFE-style baselines,
Phase 2's flow, the corrections learned from recoveries).

Each epoch trains, then scores on validation (lower is better); an epoch with a better score than all
before it keeps its state; the loop stops ``patience`` epochs after the last better one, or after
``max_epochs``. :class:`BestState` keeps and puts back modules' weights in memory where a head is not
saved to disk at every better epoch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["BestState", "Stopped", "fit_early_stopped"]


@dataclass(frozen=True)
class Stopped:
    """Where an early-stopped fit ended: the kept epoch (1-based), its validation score, epochs run."""

    best_epoch: int
    best_score: float
    epochs: int


def fit_early_stopped(
    train_epoch: Callable[[int], None],
    validate: Callable[[int], float],
    keep: Callable[[int], None],
    *,
    max_epochs: int,
    patience: int,
    progress: Callable[[int, int], None] | None = None,
) -> Stopped:
    """Run ``train_epoch(epoch)`` then ``validate(epoch)`` for epochs 1, 2, ...; ``keep(epoch)`` at each
    better score (module doc). ``progress(done, total)`` after every epoch (an early stop ends the bar
    full). Raises ValueError when no epoch gave a finite score (nothing to keep)."""
    best, best_epoch, epoch = math.inf, 0, 0
    for epoch in range(1, max_epochs + 1):
        train_epoch(epoch)
        score = validate(epoch)
        if score < best:
            best, best_epoch = score, epoch
            keep(epoch)
        if progress is not None:
            progress(epoch, max_epochs)
        if epoch - best_epoch >= patience:
            if progress is not None and epoch < max_epochs:
                progress(epoch, epoch)
            break
    if best_epoch == 0:
        raise ValueError(f"no validation score below infinity in {epoch} epochs (NaN losses?)")
    return Stopped(best_epoch, best, epoch)


class BestState:
    """The weights of ``modules`` at the best epoch, in memory: ``keep()`` copies them, ``restore()`` puts
    them back."""

    def __init__(self, *modules: Any):
        self.modules = modules
        self._states: list[dict[str, Any]] | None = None

    def keep(self, epoch: int | None = None) -> None:
        self._states = [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in self.modules]

    def restore(self) -> None:
        if self._states is None:
            raise RuntimeError("no state was kept")
        for module, state in zip(self.modules, self._states):
            module.load_state_dict(state)
