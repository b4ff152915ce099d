"""Offline metrics of a risk score: discrimination, TTF, embedding geometry, calibration.

**Weighted AUC** (``wauc``). For each failure type f with positive steps, AUC_f is the ROC-AUC of the
score separating the positive steps (y = 1) of episodes that failed with type f from **all** negative
steps (y = 0, of any episode). wAUC = sum_f n_f AUC_f / sum_f n_f, with n_f the number of positive steps
of type f. So every failure type is scored against the same negatives, and a type counts as much as it
has positives. ``auc`` is the plain ROC-AUC over all steps.

**ECE** (15 equal-width bins of the predicted probability p of y = 1):
ECE = sum_b (n_b / N) |mean(y in b) - mean(p in b)|. **Brier** = mean (p - y)^2.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import average_precision_score, roc_auc_score, silhouette_score

from vlashield.rollout.labels import FAILURE_TYPES

__all__ = [
    "brier",
    "ece",
    "episode_detection",
    "per_type_auc",
    "reliability",
    "score_metrics",
    "silhouette",
    "ttf_pearson",
    "weighted_auc",
]


def per_type_auc(score: np.ndarray, y: np.ndarray, failure_type: np.ndarray) -> dict[str, dict]:
    """{type name: {"auc", "positives"}} for each failure type with positive steps (see module doc)."""
    negatives = y == 0
    out: dict[str, dict] = {}
    if not negatives.any():
        return out
    for code in np.unique(failure_type[y == 1]):
        pos = (y == 1) & (failure_type == code)
        keep = pos | negatives
        out[FAILURE_TYPES[code]] = {
            "auc": float(roc_auc_score(pos[keep], score[keep])),
            "positives": int(pos.sum()),
        }
    return out


def weighted_auc(score: np.ndarray, y: np.ndarray, failure_type: np.ndarray) -> float:
    per_type = per_type_auc(score, y, failure_type)
    if not per_type:
        return float("nan")
    n = np.array([v["positives"] for v in per_type.values()])
    return float(np.dot(n, [v["auc"] for v in per_type.values()]) / n.sum())


def ttf_pearson(predicted: np.ndarray, ttf: np.ndarray) -> float:
    """Pearson r between predicted and true TTF (steps) over steps with a finite true TTF."""
    keep = np.isfinite(ttf)
    if keep.sum() < 3 or np.std(predicted[keep]) == 0 or np.std(ttf[keep]) == 0:
        return float("nan")
    return float(np.corrcoef(predicted[keep], ttf[keep])[0, 1])


def silhouette(z: np.ndarray, labels: np.ndarray, max_points: int = 4000, seed: int = 0) -> float:
    """Cosine silhouette of embeddings z (N, d) grouped by ``labels``, on a seeded subsample."""
    if len(np.unique(labels)) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(z), size=min(max_points, len(z)), replace=False)
    if len(np.unique(labels[idx])) < 2:
        return float("nan")
    return float(silhouette_score(z[idx], labels[idx], metric="cosine"))


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 15) -> dict[str, np.ndarray]:
    """Per equal-width bin: ``count``, mean ``confidence`` (p) and ``frequency`` of y = 1 (NaN if empty)."""
    which = np.minimum((p * bins).astype(int), bins - 1)
    count = np.bincount(which, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(which, weights=p, minlength=bins) / count
        freq = np.bincount(which, weights=y.astype(float), minlength=bins) / count
    return {"count": count, "confidence": conf, "frequency": freq, "edges": np.linspace(0, 1, bins + 1)}


def ece(p: np.ndarray, y: np.ndarray, bins: int = 15) -> float:
    r = reliability(p, y, bins)
    filled = r["count"] > 0
    gaps = np.abs(r["frequency"][filled] - r["confidence"][filled])
    return float(np.sum(r["count"][filled] * gaps) / len(p))


def brier(p: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean((p - y) ** 2))


def score_metrics(score: np.ndarray, y: np.ndarray, failure_type: np.ndarray) -> dict[str, float]:
    """``auc``, ``wauc``, ``ap`` and per-type AUCs of a per-step score against horizon labels."""
    both = len(np.unique(y)) == 2
    return {
        "auc": float(roc_auc_score(y, score)) if both else float("nan"),
        "wauc": weighted_auc(score, y, failure_type),
        "ap": float(average_precision_score(y, score)) if both else float("nan"),
        "auc_by_type": per_type_auc(score, y, failure_type),
    }


def episode_detection(first_alarm: np.ndarray, failed: np.ndarray, t_f: np.ndarray) -> dict[str, float]:
    """Episode-level TPR, FPR, balanced accuracy, and detection time (median first-alarm step of detected
    failures) and lead (median t_f - alarm), where a failure counts as detected if it alarms by t_f."""
    alarmed = first_alarm >= 0
    detected = failed & alarmed & (first_alarm <= t_f)
    tpr = float(detected.sum() / failed.sum()) if failed.any() else float("nan")
    fpr = float((alarmed & ~failed).sum() / (~failed).sum()) if (~failed).any() else float("nan")
    return {
        "tpr": tpr,
        "fpr": fpr,
        "balanced_accuracy": 0.5 * (tpr + 1.0 - fpr),
        "detection_time": float(np.median(first_alarm[detected])) if detected.any() else float("nan"),
        "lead_steps": float(np.median((t_f - first_alarm)[detected])) if detected.any() else float("nan"),
    }
