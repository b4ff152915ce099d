"""Offline metrics of a risk score: discrimination, TTF, embedding geometry, calibration.

**Weighted AUC** (``wauc``). For each failure type f with positive steps, AUC_f is the ROC-AUC of the
score separating the positive steps (y = 1) of episodes that failed with type f from **all** negative
steps (y = 0, of any episode). wAUC = sum_f n_f AUC_f / sum_f n_f, with n_f the number of positive steps
of type f. Since every type shares the negatives, this is the pooled ROC-AUC (``auc``) up to ties: one
number, not two. ``wauc_types_mean`` is the **unweighted** mean of AUC_f over types (each reported with
its episode count), where a rare type counts as much as a common one.

**What the shield can use.** A failed episode runs to the horizon after its failure point t_f, and
y_t = 1 for every t >= t_f - H, so most positive steps lie *after* t_f, where nothing can be prevented;
and successful episodes end early, so the episode step alone separates the classes. Two restrictions:

- ``*_prefailure``: only the **pre-failure steps**, t <= t_f of failed episodes and every step of
  successful ones (:func:`prefailure_mask`). Positives are then the H + 1 steps before failure.
- ``*_time_matched``: the same steps, each positive compared only with negatives from the same bin of
  the episode step (``bin_steps`` wide): sum_b P_b N_b AUC_b / sum_b P_b N_b over bins with both classes
  (P_b, N_b: positives and negatives in bin b). It is the probability that a positive step outscores a
  negative step of about the same episode step, so a score that only reads the clock gets about 0.5.
  AP is averaged over bins the same way, weighted by positives.

**ECE** (15 equal-width bins of the predicted probability p of y = 1):
ECE = sum_b (n_b / N) |mean(y in b) - mean(p in b)|. **Brier** = mean (p - y)^2.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import rankdata
from sklearn.metrics import average_precision_score, roc_auc_score, silhouette_score

from vlashield.rollout.labels import FAILURE_TYPES
from vlashield.stats import wilson_interval

__all__ = [
    "brier",
    "ece",
    "episode_detection",
    "fast_auc",
    "per_type_auc",
    "prefailure_mask",
    "reliability",
    "score_metrics",
    "shield_metrics",
    "silhouette",
    "time_matched",
    "ttf_pearson",
    "weighted_auc",
]

BIN_STEPS = 20  # width of the episode-step bins of the time-matched metrics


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


def prefailure_mask(step: np.ndarray, t_f: np.ndarray) -> np.ndarray:
    """(N,) bool: steps the shield could still act on, t <= t_f, with ``t_f`` per step (-1 for steps of
    successful episodes, which are all kept)."""
    return (t_f < 0) | (step <= t_f)


def fast_auc(y: np.ndarray, score: np.ndarray) -> float:
    """ROC-AUC by the Mann-Whitney rank sum (ties count one half), NaN without both classes; the same
    number as sklearn's ``roc_auc_score`` at a fraction of its overhead (bootstraps call it often)."""
    y = np.asarray(y).astype(bool)
    pos, neg = int(y.sum()), int((~y).sum())
    if not pos or not neg:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[y].sum() - pos * (pos + 1) / 2) / (pos * neg))


def _binned(metric, score, y, step, bin_steps: int, weight) -> float:
    bins = step // bin_steps
    values, weights = [], []
    for b in np.unique(bins):
        inside = bins == b
        pos, neg = int(y[inside].sum()), int((1 - y[inside]).sum())
        if pos and neg:
            values.append(metric(y[inside], score[inside]))
            weights.append(weight(pos, neg))
    if not weights:
        return float("nan")
    return float(np.average(values, weights=weights))


def time_matched(
    score: np.ndarray, y: np.ndarray, step: np.ndarray, bin_steps: int = BIN_STEPS, with_ap: bool = True
) -> dict:
    """``auc`` (and ``ap``) averaged within episode-step bins (module doc); NaN where no bin has both."""
    out = {"auc": _binned(fast_auc, score, y, step, bin_steps, lambda p, n: p * n)}
    if with_ap:
        out["ap"] = _binned(average_precision_score, score, y, step, bin_steps, lambda p, n: p)
    return out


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


def score_metrics(score: np.ndarray, y: np.ndarray, failure_type: np.ndarray) -> dict[str, Any]:
    """``auc``, ``wauc``, ``ap`` and per-type AUCs of a per-step score against horizon labels."""
    both = len(np.unique(y)) == 2
    return {
        "auc": float(roc_auc_score(y, score)) if both else float("nan"),
        "wauc": weighted_auc(score, y, failure_type),
        "ap": float(average_precision_score(y, score)) if both else float("nan"),
        "auc_by_type": per_type_auc(score, y, failure_type),
    }


def shield_metrics(
    score: np.ndarray,
    y: np.ndarray,
    failure_type: np.ndarray,
    step: np.ndarray,
    t_f: np.ndarray,
    episode: np.ndarray,
) -> dict[str, Any]:
    """The metrics that measure what the shield can use (module doc), all on pre-failure steps:
    ``auc_prefailure``, ``ap_prefailure``, ``auc_time_matched``, ``ap_time_matched``, ``wauc_types_mean``,
    ``ap_types_mean`` and ``by_type`` ({type: auc, ap, episodes}). Arrays are (N,) per step; ``t_f`` is
    the step's episode's failure step (-1 for successes), ``episode`` its episode index."""
    keep = prefailure_mask(step, t_f)
    s, yy, ft, st, ep = score[keep], y[keep], failure_type[keep], step[keep], episode[keep]
    both = len(np.unique(yy)) == 2
    matched = time_matched(s, yy, st)
    by_type = {}
    negatives = yy == 0
    for code in np.unique(ft[yy == 1]):
        pos = (yy == 1) & (ft == code)
        sel = pos | negatives
        by_type[FAILURE_TYPES[code]] = {
            "auc": float(roc_auc_score(pos[sel], s[sel])),
            "ap": float(average_precision_score(pos[sel], s[sel])),
            "episodes": len(np.unique(ep[pos])),
        }
    mean = (lambda k: float(np.mean([v[k] for v in by_type.values()]))) if by_type else (lambda k: np.nan)
    return {
        "auc_prefailure": float(roc_auc_score(yy, s)) if both else float("nan"),
        "ap_prefailure": float(average_precision_score(yy, s)) if both else float("nan"),
        "auc_time_matched": matched["auc"],
        "ap_time_matched": matched["ap"],
        "wauc_types_mean": mean("auc"),
        "ap_types_mean": mean("ap"),
        "by_type": by_type,
    }


def episode_detection(first_alarm: np.ndarray, failed: np.ndarray, t_f: np.ndarray) -> dict[str, Any]:
    """Episode-level TPR, FPR (with their counts and Wilson 95% intervals), balanced accuracy, detection
    time (median first-alarm step of detected failures) and lead (median t_f - alarm). A failure counts
    as detected only if its first alarm comes at t <= t_f: an alarm after the failure point is too late
    for the shield; any alarm in a successful episode is a false one."""
    alarmed = first_alarm >= 0
    detected = failed & alarmed & (first_alarm <= t_f)
    false_alarms, n_fail, n_succ = int((alarmed & ~failed).sum()), int(failed.sum()), int((~failed).sum())
    tpr = float(detected.sum() / n_fail) if n_fail else float("nan")
    fpr = float(false_alarms / n_succ) if n_succ else float("nan")
    return {
        "tpr": tpr,
        "fpr": fpr,
        "tpr_ci95": list(wilson_interval(int(detected.sum()), n_fail)),
        "fpr_ci95": list(wilson_interval(false_alarms, n_succ)),
        "detected": int(detected.sum()),
        "failed_episodes": n_fail,
        "false_alarms": false_alarms,
        "successful_episodes": n_succ,
        "balanced_accuracy": 0.5 * (tpr + 1.0 - fpr),
        "detection_time": float(np.median(first_alarm[detected])) if detected.any() else float("nan"),
        "lead_steps": float(np.median((t_f - first_alarm)[detected])) if detected.any() else float("nan"),
    }
