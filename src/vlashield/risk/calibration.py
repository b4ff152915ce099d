"""Temperature scaling (Guo et al. 2017): one scalar T > 0 with p = sigmoid(logit / T), fitted by NLL."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import expit

__all__ = ["TemperatureScaler"]


class TemperatureScaler:
    """scikit-learn-style: ``fit(logits, y)`` on held-out data, then ``predict_proba(logits)``."""

    def __init__(self, bounds: tuple[float, float] = (0.05, 20.0)):
        self.bounds = bounds
        self.temperature_: float | None = None

    @staticmethod
    def _check(logits: np.ndarray, y: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        logits = np.asarray(logits, dtype=np.float64)
        if logits.ndim != 1 or not np.isfinite(logits).all():
            raise ValueError(f"logits must be a finite 1-D array, got shape {logits.shape}")
        if y is not None:
            y = np.asarray(y, dtype=np.float64)
            if y.shape != logits.shape or not np.isin(y, (0.0, 1.0)).all():
                raise ValueError("y must be 0/1 labels of the same length as logits")
        return logits, y

    @staticmethod
    def nll(logits: np.ndarray, y: np.ndarray, temperature: float = 1.0) -> float:
        """Mean negative log-likelihood of labels under p = sigmoid(logits / T)."""
        z = logits / temperature
        return float(np.mean(np.logaddexp(0.0, z) - y * z))

    def fit(self, logits: np.ndarray, y: np.ndarray) -> TemperatureScaler:
        logits, y = self._check(logits, y)
        lo, hi = np.log(self.bounds)
        res = minimize_scalar(
            lambda log_t: self.nll(logits, y, np.exp(log_t)), bounds=(lo, hi), method="bounded"
        )
        self.temperature_ = float(np.exp(res.x))
        return self

    def predict_proba(self, logits: np.ndarray) -> np.ndarray:
        if self.temperature_ is None:
            raise RuntimeError("TemperatureScaler is not fitted: call fit(logits, y) first")
        logits, _ = self._check(logits)
        return expit(logits / self.temperature_)
