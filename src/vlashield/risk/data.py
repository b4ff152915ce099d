"""The risk head's input: per-step activations of the captured sites with labels, and sliding windows.

A :class:`StepData` holds one split of a rollout dataset in memory, steps of all its episodes
concatenated (N steps in all). A window of W steps ending at step t covers t-W+1..t of the same
episode; steps before the episode's first are **edge-padded** (they repeat step 0), so a window at an
episode start sees a constant history rather than zeros or another episode.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlashield.rollout.dataset import RolloutDataset
from vlashield.rollout.labels import FAILURE_TYPES

__all__ = [
    "StepData",
    "cached_splits",
    "load_split",
    "window_indices",
]


@dataclass
class StepData:
    """Steps of a set of episodes. Arrays are (N, ...) and aligned; ``acts[site]`` is (N, D_site)."""

    acts: dict[str, np.ndarray]  # float32 activations per site
    y: np.ndarray  # (N,) int8: failure within H steps
    ttf: np.ndarray  # (N,) float32 steps to failure, NaN for successful episodes (masked)
    failure_type: np.ndarray  # (N,) int8 code into FAILURE_TYPES, the episode's type ("none" = success)
    episode: np.ndarray  # (N,) int32 index into ``episodes``
    step: np.ndarray  # (N,) int32 step within the episode
    episodes: list[dict[str, Any]]  # the dataset's episode rows

    def __post_init__(self) -> None:
        n = len(self.y)
        for name, arr in {**self.acts, "ttf": self.ttf, "episode": self.episode, "step": self.step}.items():
            if len(arr) != n:
                raise ValueError(f"StepData: {name} has {len(arr)} steps, labels have {n}")
        for site, arr in self.acts.items():
            if arr.ndim != 2:
                raise ValueError(f"activations of {site} must be (N, D), got shape {arr.shape}")
            if not np.isfinite(arr).all():
                bad = int((~np.isfinite(arr)).any(axis=1).sum())
                raise ValueError(f"activations of {site} hold non-finite values in {bad} steps")

    def __len__(self) -> int:
        return len(self.y)

    @property
    def sites(self) -> dict[str, int]:
        return {site: arr.shape[1] for site, arr in self.acts.items()}

    def _bounds(self) -> np.ndarray:
        """(E + 1,) first step of each episode, then N."""
        return np.r_[0, np.flatnonzero(np.diff(self.episode)) + 1, len(self.episode)]

    @property
    def starts(self) -> np.ndarray:
        """(N,) index of the first step of each step's episode."""
        bounds = self._bounds()
        return np.repeat(bounds[:-1], np.diff(bounds))

    def type_names(self) -> np.ndarray:
        return np.asarray(FAILURE_TYPES)[self.failure_type]

    def episode_slices(self) -> list[slice]:
        """One slice per episode, in order."""
        return [slice(a, b) for a, b in itertools.pairwise(self._bounds())]

    def per_step(self, key: str) -> np.ndarray:
        """(N,) an episode-row field (``t_f``, ``task``, ``variant``, ...) repeated for each step."""
        return np.asarray([e[key] for e in self.episodes])[self.episode]

    def loss_weights(self, post_failure_weight: float) -> np.ndarray:
        """(N,) float32 per-step loss weights: 1, or ``post_failure_weight`` for steps after their
        episode's failure point t_f (the aftermath, where nothing can be prevented any more)."""
        t_f = self.per_step("t_f")
        return np.where((t_f >= 0) & (self.step > t_f), post_failure_weight, 1.0).astype(np.float32)

    def episode_outcomes(self) -> tuple[np.ndarray, np.ndarray]:
        """(E,) failed (bool) and t_f (int, -1 for successes) per episode, in order."""
        failed = np.array([not e["success"] for e in self.episodes])
        t_f = np.array([int(e["t_f"]) for e in self.episodes])
        return failed, t_f


def load_split(dataset: RolloutDataset, split: str, sites: Sequence[str] | None = None) -> StepData:
    """Load split ``train``/``val``/``test`` (or ``all``) of ``dataset`` for ``sites`` (default: all)."""
    # the dataset's fixed order, whichever worker's shard holds an episode: same data, same batches
    episodes = dataset.episodes if split == "all" else dataset.split_episodes(split)
    if not episodes:
        raise ValueError(f"{dataset.path}: split {split!r} has no episodes")
    sites = list(sites or dataset.sites)
    unknown = [s for s in sites if s not in dataset.sites]
    if unknown:
        raise ValueError(f"{dataset.path} has no site(s) {unknown}; it holds {list(dataset.sites)}")
    lengths = np.array([e["length"] for e in episodes])
    return StepData(
        acts={s: dataset.steps(f"act.{s}", episodes).astype(np.float32) for s in sites},
        y=dataset.steps("y", episodes).astype(np.int8),
        ttf=dataset.steps("ttf", episodes).astype(np.float32),
        failure_type=dataset.steps("failure_type", episodes).astype(np.int8),
        episode=np.repeat(np.arange(len(episodes), dtype=np.int32), lengths),
        step=dataset.steps("step", episodes).astype(np.int32),
        episodes=episodes,
    )


def window_indices(index: np.ndarray, starts: np.ndarray, window: int) -> np.ndarray:
    """Row indices of the W-step windows ending at steps ``index``: (B,) -> (B, W), edge-padded."""
    offsets = np.arange(1 - window, 1)  # -W+1 .. 0
    return np.maximum(index[:, None] + offsets[None], starts[index][:, None])


# Splits read so far, per dataset object and split membership: the stages of one run (and the four
# ablation runs) read each split from disk once. Keyed by the episode ids, so a re-split is re-read.
_LOADED: weakref.WeakKeyDictionary[RolloutDataset, dict[tuple, StepData]] = weakref.WeakKeyDictionary()


def cached_splits(dataset: RolloutDataset, *names: str) -> list[StepData]:
    """:func:`load_split` of each of ``names``, each read from disk once per dataset object and split
    membership (the stages of one run and the ablation runs share them)."""
    splits = dataset.splits() or {}
    cache = _LOADED.setdefault(dataset, {})
    out = []
    for name in names:
        key = (name, tuple(splits.get(name, ())))
        if key not in cache:
            cache[key] = load_split(dataset, name)
        out.append(cache[key])
    return out
