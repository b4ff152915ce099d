"""Binomial success rates with Wilson score intervals, the paired statistics of matched runs, and
bootstrap intervals over episodes.

**Bootstrap over episodes** (:func:`episode_bootstrap`), stratified by outcome. Steps of one episode are
not independent (a window slides over them, and one episode's failure labels H + 1 steps at once), so
the unit of resampling is the episode: each resample draws the failed episodes with replacement from the
failed ones and the successful from the successful ones (the split's outcome mix is kept), concatenates
their steps and recomputes every statistic on them. The interval of a statistic is the (2.5, 97.5)
percentile of its resampled values (percentile bootstrap); a margin between two scores is resampled as
one statistic on the same episodes, so it carries their correlation.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest, norm

__all__ = [
    "PairedOutcomes",
    "SuccessRate",
    "episode_bootstrap",
    "mcnemar_exact",
    "paired_difference_interval",
    "wilson_interval",
]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (0, 1) when n == 0.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with p = successes / n.
    """
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}, {n}")
    if n == 0:
        return 0.0, 1.0
    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class SuccessRate:
    successes: int
    n: int

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")

    def to_dict(self) -> dict[str, object]:
        """JSON form used in every results file: ``success_rate``, ``ci95`` [lo, hi], ``n``."""
        return {"success_rate": self.rate, "ci95": list(wilson_interval(self.successes, self.n)), "n": self.n}


def mcnemar_exact(rescues: int, harms: int) -> float:
    """Two-sided exact McNemar p-value over the discordant pairs: a binomial test of ``rescues`` among
    ``rescues + harms`` at 1/2 (1.0 when no pair is discordant)."""
    if rescues < 0 or harms < 0:
        raise ValueError(f"counts must be >= 0, got {rescues}, {harms}")
    n = rescues + harms
    return 1.0 if n == 0 else float(binomtest(rescues, n, 0.5).pvalue)


def paired_difference_interval(
    both: int, rescues: int, harms: int, neither: int, confidence: float = 0.95
) -> tuple[float, float]:
    """Newcombe's hybrid score interval (his method 10, with the continuity-corrected correlation) for
    SR(shield) - SR(base) over paired runs: ``both`` succeeded, ``rescues`` (shield only), ``harms``
    (base only), ``neither``. With no discordant pair it still has width (about +-0.04 at n = 50)."""
    n = both + rescues + harms + neither
    if n == 0:
        return -1.0, 1.0
    p1, p2 = (both + rescues) / n, (both + harms) / n
    l1, u1 = wilson_interval(both + rescues, n, confidence)
    l2, u2 = wilson_interval(both + harms, n, confidence)
    margins = (both + rescues) * (harms + neither) * (both + harms) * (rescues + neither)
    cross: float = both * neither - rescues * harms
    if cross > 0:  # Newcombe's continuity correction of the correlation
        cross = max(cross - n / 2, 0.0)
    phi = cross / math.sqrt(margins) if margins else 0.0
    lower = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    upper = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    d = p1 - p2
    return max(-1.0, d - lower), min(1.0, d + upper)


@dataclass(frozen=True)
class PairedOutcomes:
    """The paired outcomes of two arms run on the same episodes (a base arm and a treated one: a shield,
    an actuator, a correction): ``both`` succeeded, ``rescues`` (treated only), ``harms`` (base only),
    ``neither``. The one place paired figures are computed from; ``+`` pools blocks."""

    both: int = 0
    rescues: int = 0
    harms: int = 0
    neither: int = 0

    @classmethod
    def of(cls, pairs: Iterable[tuple[bool, bool]]) -> PairedOutcomes:
        """From ``(base success, treated success)`` pairs."""
        counts = Counter((bool(b), bool(t)) for b, t in pairs)
        return cls(counts[True, True], counts[False, True], counts[True, False], counts[False, False])

    def __add__(self, other: PairedOutcomes) -> PairedOutcomes:
        return PairedOutcomes(
            self.both + other.both,
            self.rescues + other.rescues,
            self.harms + other.harms,
            self.neither + other.neither,
        )

    @property
    def n(self) -> int:
        return self.both + self.rescues + self.harms + self.neither

    @property
    def base_sr(self) -> float:
        return (self.both + self.harms) / self.n

    @property
    def treated_sr(self) -> float:
        return (self.both + self.rescues) / self.n

    @property
    def delta(self) -> float:
        """SR(treated) - SR(base)."""
        return (self.rescues - self.harms) / self.n

    def delta_ci95(self) -> list[float]:
        """Newcombe's paired interval of :attr:`delta` (:func:`paired_difference_interval`)."""
        return list(paired_difference_interval(self.both, self.rescues, self.harms, self.neither))

    def p_value(self) -> float:
        """Exact McNemar over the discordant pairs."""
        return mcnemar_exact(self.rescues, self.harms)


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
