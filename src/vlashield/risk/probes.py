"""Linear probes: how readable is near-term failure from each captured layer (the paper's Figure 2)?

For every site and every failure type f, a logistic regression on single-step activations (standardised)
separates the positive steps of type f (y = 1, episode failed with f) from all negative steps; it is
fitted on the training split and scored by ROC-AUC on held-out steps. An ``all`` probe separates every
positive step from the negatives (its weighted AUC is the site's headline figure).

**Choosing the injection layer.** Sites are ranked by the ``all`` probe's wAUC on the *validation* split
(the test split only reports). Among sites within ``tie_tolerance`` of the best, the earliest in forward
order wins: a correction made there has the most downstream layers to propagate through before the
action is decoded (the paper's reason for layer 11 over the tied 12 and 13).
"""

from __future__ import annotations

import numpy as np
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler

from vlashield.risk.data import StepData
from vlashield.risk.metrics import time_matched, weighted_auc
from vlashield.rollout.labels import FAILURE_TYPES

__all__ = ["choose_injection_site", "lda_projection", "probe_layers"]


def _probe() -> Pipeline:
    return make_pipeline(StandardScaler(), LogisticRegression(C=0.1, max_iter=500))


def _auc(model, x: np.ndarray, pos: np.ndarray, neg: np.ndarray) -> float:
    keep = pos | neg
    if pos.sum() == 0 or neg.sum() == 0:
        return float("nan")
    return float(roc_auc_score(pos[keep], model.decision_function(x[keep])))


def probe_layers(train: StepData, evals: dict[str, StepData]) -> dict[str, dict]:
    """{site: {split: {"all": wAUC, "time_matched": AUC within episode-step bins, "auc_by_type": {type:
    AUC}}}} for each split in ``evals`` (the injection site is still chosen by wAUC)."""
    results: dict[str, dict] = {}
    types = [int(c) for c in np.unique(train.failure_type[train.y == 1])]
    for site, x in train.acts.items():
        neg = train.y == 0
        all_probe = _probe().fit(x, train.y)
        per_type = {}
        for code in types:
            pos = (train.y == 1) & (train.failure_type == code)
            keep = pos | neg
            per_type[code] = _probe().fit(x[keep], pos[keep])
        results[site] = {}
        for split, data in evals.items():
            xe = data.acts[site]
            score = all_probe.decision_function(xe)
            by_type = {
                FAILURE_TYPES[code]: _auc(model, xe, (data.y == 1) & (data.failure_type == code), data.y == 0)
                for code, model in per_type.items()
            }
            results[site][split] = {
                "all": weighted_auc(score, data.y, data.failure_type),
                "time_matched": time_matched(score, data.y, data.step, with_ap=False)["auc"],
                "auc_by_type": by_type,
            }
    return results


def choose_injection_site(probes: dict[str, dict], split: str = "val", tie_tolerance: float = 0.01) -> dict:
    """The injection site and why (see module doc); ``probes`` in forward order, from :func:`probe_layers`."""
    scores = {site: r[split]["all"] for site, r in probes.items()}
    finite = {s: v for s, v in scores.items() if np.isfinite(v)}
    if not finite:
        raise ValueError(
            f"no site has a finite probe wAUC on the {split} split: it needs both positive (y = 1) and "
            "negative steps; collect more episodes or change the split fractions"
        )
    best_site = max(finite, key=lambda site: finite[site])
    tied = [s for s in probes if s in finite and finite[s] >= finite[best_site] - tie_tolerance]
    site = tied[0]
    reason = (
        f"highest {split} probe wAUC ({finite[best_site]:.3f} at {best_site})"
        if site == best_site
        else f"within {tie_tolerance} of the best {split} wAUC ({finite[best_site]:.3f} at {best_site}) "
        f"and earliest of the tied sites {tied}, leaving the most layers downstream of the correction"
    )
    return {"site": site, "wauc": finite[site], "tied": tied, "reason": reason}


def lda_projection(data: StepData, site: str, max_points: int = 3000, seed: int = 0) -> dict[str, np.ndarray]:
    """LDA of one site's activations by class: positive steps by failure type, and successful episodes'
    steps as ``none``. Returns ``coords`` (n, 1 or 2) and ``labels`` (n,) names, on a seeded subsample."""
    success = data.failure_type == FAILURE_TYPES.index("none")
    keep = np.flatnonzero((data.y == 1) | success)
    rng = np.random.default_rng(seed)
    keep = rng.choice(keep, size=min(max_points, len(keep)), replace=False)
    labels = data.type_names()[keep]
    classes = np.unique(labels)
    if len(classes) < 2:
        raise ValueError(f"LDA needs at least two classes, {site} data has {list(classes)}")
    x = StandardScaler().fit_transform(data.acts[site][keep])
    lda = LinearDiscriminantAnalysis(n_components=min(2, len(classes) - 1))
    return {"coords": lda.fit_transform(x, labels), "labels": labels}
