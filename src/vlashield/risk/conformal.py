"""Functional conformal band over score traces (SAFE, Gu et al. 2025): alarms with bounded false alarms.

Calibrated on the score traces s_t of n **successful** rollouts (each held at its last value up to the
horizon T, since successes end early): per-step mean mu_t and spread sigma_t, and the sup-statistic
m_i = max_t (s_t^i - mu_t) / sigma_t of each rollout. With lambda the ceil((n + 1)(1 - alpha))-th smallest
m_i, the band is b_t = mu_t + lambda sigma_t, and a new successful rollout crosses it anywhere with
probability <= alpha (split-conformal guarantee, exchangeable rollouts). A rollout alarms at the first t
with s_t > b_t.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["FunctionalConformalBand"]


class FunctionalConformalBand:
    def __init__(self, alpha: float = 0.1, horizon: int = 200, min_sigma: float = 1e-3):
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        self.alpha, self.horizon, self.min_sigma = alpha, horizon, min_sigma
        self.band_: np.ndarray | None = None

    def _held(self, trace: np.ndarray) -> np.ndarray:
        trace = np.asarray(trace, dtype=np.float64)[: self.horizon]
        if len(trace) == 0 or not np.isfinite(trace).all():
            raise ValueError("score traces must be non-empty and finite")
        return np.pad(trace, (0, self.horizon - len(trace)), mode="edge")

    def fit(self, success_traces: Sequence[np.ndarray]) -> FunctionalConformalBand:
        if len(success_traces) < 2:
            raise ValueError(f"need at least 2 successful calibration rollouts, got {len(success_traces)}")
        s = np.stack([self._held(t) for t in success_traces])  # (n, T)
        mu, sigma = s.mean(0), np.maximum(s.std(0), self.min_sigma)
        sup = np.sort(((s - mu) / sigma).max(1))
        n = len(sup)
        rank = math.ceil((n + 1) * (1 - self.alpha))
        lam = sup[min(rank, n) - 1] if rank <= n else sup[-1] + 1e-9  # too few rollouts: the max
        self.band_ = mu + lam * sigma
        return self

    def first_alarm(self, trace: np.ndarray) -> int:
        """First step at which ``trace`` exceeds the band, or -1."""
        if self.band_ is None:
            raise RuntimeError("FunctionalConformalBand is not fitted")
        trace = np.asarray(trace, dtype=np.float64)[: self.horizon]
        above = trace > self.band_[: len(trace)]
        return int(np.argmax(above)) if above.any() else -1
