"""Bootstrap intervals over test episodes, stratified by outcome.

Steps of one episode are not independent (a window slides over them, and one episode's failure labels
H + 1 steps at once), so the unit of resampling is the episode: each resample draws the failed episodes
with replacement from the failed ones and the successful from the successful ones (the split's outcome
mix is kept), concatenates their steps and recomputes every statistic on them. The interval of a
statistic is the (2.5, 97.5) percentile of its resampled values (percentile bootstrap); a margin between
two scores is resampled as one statistic on the same episodes, so it carries their correlation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["episode_bootstrap"]


def episode_bootstrap(
    statistic: Callable[[np.ndarray], dict[str, float]],
    episode_slices: Sequence[slice],
    failed: np.ndarray,
    n_resamples: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, dict[str, float | list[float]]]:
    """``{name: {"value", "ci95": [lo, hi], "std"}}`` for each statistic ``statistic(index)`` returns.

    ``statistic`` maps step indices (M,) into the arrays it closes over to ``{name: value}``;
    ``episode_slices`` (E,) and ``failed`` (E,) bool describe the episodes. ``value`` is the statistic on
    all steps; resamples where a statistic is undefined (NaN) are left out of its interval.
    ``progress(done, total)`` is called after each resample.
    """
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be >= 1, got {n_resamples}")
    failed = np.asarray(failed, dtype=bool)
    if len(failed) != len(episode_slices):
        raise ValueError(f"{len(episode_slices)} episodes but {len(failed)} outcomes")
    steps = [np.arange(sl.start, sl.stop) for sl in episode_slices]
    point = statistic(np.concatenate(steps))
    rng = np.random.default_rng(seed)
    strata = [np.flatnonzero(failed), np.flatnonzero(~failed)]
    draws: dict[str, list[float]] = {name: [] for name in point}
    for r in range(n_resamples):
        chosen = np.concatenate([rng.choice(s, size=len(s)) for s in strata if len(s)])
        for name, value in statistic(np.concatenate([steps[e] for e in chosen])).items():
            draws[name].append(value)
        if progress is not None:
            progress(r + 1, n_resamples)
    tail = 100 * (1 - confidence) / 2
    out: dict[str, dict[str, float | list[float]]] = {}
    for name, value in point.items():
        values = np.asarray(draws[name], dtype=float)
        values = values[np.isfinite(values)]
        lo, hi = np.percentile(values, [tail, 100 - tail]) if len(values) else (np.nan, np.nan)
        std = float(values.std()) if len(values) else float("nan")
        out[name] = {"value": float(value), "ci95": [float(lo), float(hi)], "std": std}
    return out
