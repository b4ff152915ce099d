"""Functional conformal band over score traces (SAFE, Gu et al. 2025): alarms with bounded false alarms.

Calibrated on the score traces s_t of **successful** rollouts (each held at its last value up to the
horizon T, since successes end early), split in two halves. The first half (n_1 rollouts) fixes the
band's shape: per-step mean mu_t and spread sigma_t. The second half (n_2 rollouts) sets its height:
the sup-statistic m_i = max_t (s_t^i - mu_t) / sigma_t of each of its rollouts, and lambda the
ceil((n_2 + 1)(1 - alpha))-th smallest m_i. The band is b_t = mu_t + lambda sigma_t, and a new
successful rollout, exchangeable with the second half, crosses it anywhere with probability <= alpha
(split-conformal guarantee). The guarantee needs the shape to be fitted on rollouts the quantile does not
see: taking mu, sigma and lambda from the same rollouts makes them look tighter than new ones and the
realised FPR exceeds alpha. With too few rollouts for the rank (n_2 < 1 / alpha - 1) the band sits just
above the largest m_i, and the guarantee does not hold. A rollout alarms at the first t with s_t > b_t.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["FunctionalConformalBand"]


class FunctionalConformalBand:
    def __init__(self, alpha: float = 0.1, horizon: int = 200, min_sigma: float = 1e-3, seed: int = 0):
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        self.alpha, self.horizon, self.min_sigma, self.seed = alpha, horizon, min_sigma, seed
        self.band_: np.ndarray | None = None

    def _held(self, trace: np.ndarray) -> np.ndarray:
        trace = np.asarray(trace, dtype=np.float64)[: self.horizon]
        if len(trace) == 0 or not np.isfinite(trace).all():
            raise ValueError("score traces must be non-empty and finite")
        return np.pad(trace, (0, self.horizon - len(trace)), mode="edge")

    def fit(self, success_traces: Sequence[np.ndarray]) -> FunctionalConformalBand:
        """Shape from a seeded half of ``success_traces``, height from the other half (module doc)."""
        if len(success_traces) < 4:
            raise ValueError(f"need at least 4 successful calibration rollouts, got {len(success_traces)}")
        s = np.stack([self._held(t) for t in success_traces])  # (n, T)
        order = np.random.default_rng(self.seed).permutation(len(s))
        shape, height = s[order[: len(s) // 2]], s[order[len(s) // 2 :]]
        mu, sigma = shape.mean(0), np.maximum(shape.std(0), self.min_sigma)
        sup = np.sort(((height - mu) / sigma).max(1))
        n = len(sup)
        rank = math.ceil((n + 1) * (1 - self.alpha))
        self.exact_ = rank <= n
        self.lambda_ = sup[rank - 1] if self.exact_ else sup[-1] + 1e-9  # too few rollouts: the max
        self.band_ = mu + self.lambda_ * sigma
        return self

    def first_alarm(self, trace: np.ndarray) -> int:
        """First step at which ``trace`` exceeds the band, or -1."""
        if self.band_ is None:
            raise RuntimeError("FunctionalConformalBand is not fitted")
        trace = np.asarray(trace, dtype=np.float64)[: self.horizon]
        above = trace > self.band_[: len(trace)]
        return int(np.argmax(above)) if above.any() else -1
