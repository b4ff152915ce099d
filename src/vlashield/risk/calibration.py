"""Calibration maps from the risk head's logit to p_t, and the choice between them on validation.

Two maps, both scikit-learn-style (``fit(logits, y)`` on held-out data, then ``predict_proba(logits)``):

- ``TemperatureScaler`` (Guo et al. 2017): p = sigmoid(logit / T), one scalar T > 0 fitted by NLL;
- ``IsotonicCalibrator``: a monotone step map fitted by isotonic regression (scikit-learn), stored as
  its knots and applied by linear interpolation between them, clipped to [1e-3, 1 - 1e-3] so that
  log-losses stay finite.

Both keep the order of the logits (up to ties), so rankings and AUCs are unchanged. ``choose_calibrator``
picks one by 2-fold cross-fitting over episodes of the validation split: fit on one half's episodes,
ECE on the other's, summed over both folds; the lower total wins and is refitted on all of it. A map
serialises to a small JSON dict (``to_dict`` / ``calibrator_from_dict``) stored with the head.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import expit
from sklearn.isotonic import IsotonicRegression

from vlashield.risk.metrics import ece

__all__ = [
    "CALIBRATORS",
    "IsotonicCalibrator",
    "TemperatureScaler",
    "calibrator_from_dict",
    "choose_calibrator",
]


def _check_logits(logits: np.ndarray) -> np.ndarray:
    logits = np.asarray(logits, dtype=np.float64)
    if logits.ndim != 1 or not np.isfinite(logits).all():
        raise ValueError(f"logits must be a finite 1-D array, got shape {logits.shape}")
    return logits


def _check(logits: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    logits = _check_logits(logits)
    y = np.asarray(y, dtype=np.float64)
    if y.shape != logits.shape or not np.isin(y, (0.0, 1.0)).all():
        raise ValueError("y must be 0/1 labels of the same length as logits")
    return logits, y


class TemperatureScaler:
    """p = sigmoid(logit / T); ``temperature_`` is T after ``fit``."""

    method = "temperature"

    def __init__(self, bounds: tuple[float, float] = (0.05, 20.0)):
        self.bounds = bounds
        self.temperature_: float | None = None

    @staticmethod
    def nll(logits: np.ndarray, y: np.ndarray, temperature: float = 1.0) -> float:
        """Mean negative log-likelihood of labels under p = sigmoid(logits / T)."""
        z = logits / temperature
        return float(np.mean(np.logaddexp(0.0, z) - y * z))

    def fit(self, logits: np.ndarray, y: np.ndarray) -> TemperatureScaler:
        logits, y = _check(logits, y)
        lo, hi = np.log(self.bounds)
        res = minimize_scalar(
            lambda log_t: self.nll(logits, y, np.exp(log_t)), bounds=(lo, hi), method="bounded"
        )
        self.temperature_ = float(np.exp(res.x))
        return self

    def predict_proba(self, logits: np.ndarray) -> np.ndarray:
        if self.temperature_ is None:
            raise RuntimeError("TemperatureScaler is not fitted: call fit(logits, y) first")
        logits = _check_logits(logits)
        return expit(logits / self.temperature_)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "temperature": self.temperature_}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemperatureScaler:
        out = cls()
        out.temperature_ = float(d["temperature"])
        if not out.temperature_ > 0:
            raise ValueError(f"temperature must be > 0, got {out.temperature_}")
        return out


class IsotonicCalibrator:
    """Monotone map logit -> p; ``logit_knots_`` / ``p_knots_`` (K,) after ``fit``."""

    method = "isotonic"
    P_RANGE = (1e-3, 1 - 1e-3)

    def __init__(self):
        self.logit_knots_: np.ndarray | None = None
        self.p_knots_: np.ndarray | None = None

    def fit(self, logits: np.ndarray, y: np.ndarray) -> IsotonicCalibrator:
        logits, y = _check(logits, y)
        iso = IsotonicRegression(y_min=self.P_RANGE[0], y_max=self.P_RANGE[1], out_of_bounds="clip")
        iso.fit(logits, y)
        self.logit_knots_, self.p_knots_ = iso.X_thresholds_, iso.y_thresholds_
        return self

    def _knots(self) -> tuple[np.ndarray, np.ndarray]:
        if self.logit_knots_ is None or self.p_knots_ is None:
            raise RuntimeError("IsotonicCalibrator is not fitted: call fit(logits, y) first")
        return self.logit_knots_, self.p_knots_

    def predict_proba(self, logits: np.ndarray) -> np.ndarray:
        knots = self._knots()
        return np.interp(_check_logits(logits), *knots)

    def to_dict(self) -> dict[str, Any]:
        logit_knots, p_knots = self._knots()
        return {"method": self.method, "logit_knots": logit_knots.tolist(), "p_knots": p_knots.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IsotonicCalibrator:
        out = cls()
        out.logit_knots_ = np.asarray(d["logit_knots"], dtype=np.float64)
        out.p_knots_ = np.asarray(d["p_knots"], dtype=np.float64)
        if (
            out.logit_knots_.ndim != 1
            or out.logit_knots_.shape != out.p_knots_.shape
            or len(out.logit_knots_) == 0
            or np.any(np.diff(out.logit_knots_) < 0)
            or np.any(np.diff(out.p_knots_) < 0)
        ):
            raise ValueError("isotonic calibration knots must be two equal-length non-decreasing lists")
        return out


CALIBRATORS = {c.method: c for c in (TemperatureScaler, IsotonicCalibrator)}


def calibrator_from_dict(d: dict[str, Any]) -> TemperatureScaler | IsotonicCalibrator:
    """The map a ``to_dict`` wrote; a clear error for an unknown method or malformed parameters."""
    method = d.get("method") if isinstance(d, dict) else None
    if method not in CALIBRATORS:
        raise ValueError(f"unknown calibration {method!r}; known: {sorted(CALIBRATORS)}")
    try:
        return CALIBRATORS[method].from_dict(d)
    except (KeyError, TypeError) as err:
        raise ValueError(f"{method} calibration is malformed ({err})") from err


def choose_calibrator(
    logits: np.ndarray, y: np.ndarray, episode: np.ndarray, seed: int = 0
) -> tuple[TemperatureScaler | IsotonicCalibrator, dict[str, float]]:
    """The map of ``CALIBRATORS`` with the lowest 2-fold cross-fitted ECE over ``episode`` groups (N,),
    refitted on all N steps; also returns each method's cross-fitted ECE."""
    logits, y = _check(logits, y)
    groups, group_of_step = np.unique(np.asarray(episode), return_inverse=True)
    if len(groups) < 4:
        raise ValueError(f"choosing a calibration needs >= 4 episodes, got {len(groups)}")
    fold = np.random.default_rng(seed).permutation(len(groups)) % 2
    fold_of_step = fold[group_of_step]
    cv_ece: dict[str, float] = {}
    for method, cls in CALIBRATORS.items():
        p = np.empty_like(logits)
        for k in (0, 1):
            fit_on, judge_on = fold_of_step != k, fold_of_step == k
            p[judge_on] = cls().fit(logits[fit_on], y[fit_on]).predict_proba(logits[judge_on])
        cv_ece[method] = ece(p, y)
    best = min(cv_ece, key=lambda method: cv_ece[method])
    return CALIBRATORS[best]().fit(logits, y), cv_ece
