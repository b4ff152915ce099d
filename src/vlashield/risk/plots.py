"""Phase 1 figures as PNG files: probe AUC by layer (Fig. 2), LDA (Fig. 3), reliability (Fig. 5), gate sweep
(Fig. 6) and training curves. Each function writes one file and returns its path."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = [
    "plot_gate_sweep",
    "plot_lda",
    "plot_probe_auc",
    "plot_reliability",
    "plot_training",
    "save_figure",
]


def save_figure(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_probe_auc(probes: dict[str, dict], path: Path, split: str = "test") -> Path:
    """Linear-probe AUC per captured layer: time-matched over all failure types first (the figure the
    shield's detection is judged by: steps compared at the same episode step), then the all-step AUCs
    (pooled wAUC and per failure type), which the clock alone can push up."""
    sites = list(probes)
    types = sorted({t for r in probes.values() for t in r[split]["auc_by_type"]})
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(sites))
    matched = [probes[s][split].get("time_matched", np.nan) for s in sites]
    ax.plot(x, matched, "ks-", lw=2, label="all types, time-matched")
    pooled = [probes[s][split]["all"] for s in sites]
    ax.plot(x, pooled, "k^:", alpha=0.6, label="all types, all steps (wAUC)")
    for t in types:
        auc = [probes[s][split]["auc_by_type"].get(t, np.nan) for s in sites]
        ax.plot(x, auc, "o--", alpha=0.5, label=f"{t}, all steps")
    ax.set_xticks(x, [s.split(".")[-1] for s in sites])
    ax.set_xlabel("captured layer (" + sites[0].rsplit(".", 1)[0] + ".<k>)")
    ax.set_ylabel(f"linear probe ROC-AUC ({split})")
    ax.set_ylim(0.4, 1.0)
    ax.axhline(0.5, color="grey", lw=0.5)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def plot_lda(coords: np.ndarray, labels: np.ndarray, site: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5, 4))
    for name in np.unique(labels):
        pts = coords[labels == name]
        if coords.shape[1] == 1:
            ax.hist(pts[:, 0], bins=40, alpha=0.5, label=name)
        else:
            ax.scatter(pts[:, 0], pts[:, 1], s=4, alpha=0.5, label=name)
    ax.set_title(f"LDA of {site} by failure type")
    ax.legend(fontsize=8, markerscale=3)
    return save_figure(fig, path)


def plot_reliability(panels: dict[str, tuple[dict, dict, float, float]], path: Path) -> Path:
    """Reliability diagrams, one panel per step set (title -> (before, after, ECE before, ECE after)),
    the step set the calibration map serves first."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4.5), squeeze=False)
    for ax, (title, (before, after, ece_before, ece_after)) in zip(axes[0], panels.items()):
        centres = 0.5 * (before["edges"][:-1] + before["edges"][1:])
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8)
        for rel, name, ece in ((before, "before", ece_before), (after, "after", ece_after)):
            filled = rel["count"] > 0
            label = f"{name} (ECE {ece:.3f})"
            ax.plot(rel["confidence"][filled], rel["frequency"][filled], "o-", label=label)
        ax.bar(centres, before["count"] / max(before["count"].sum(), 1), width=1 / len(centres), alpha=0.15,
               color="k")  # fmt: skip
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("predicted risk")
        ax.set_ylabel("observed frequency of failure within H")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_gate_sweep(
    rows: list[dict],
    path: Path,
    max_fpr: float | None = None,
    marked: dict[str, dict | None] | None = None,
    title: str | None = None,
) -> Path:
    """Episode TPR and median lead against episode FPR, one point per setting coloured by delta_high
    (delta_low and K do not move the first alarm); a dashed line at ``max_fpr`` and the ``marked``
    settings (label -> sweep row) drawn over them."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    fpr = np.array([r["episode_fpr"] for r in rows])
    dh = [r["delta_high"] for r in rows]
    for ax, key, label in (
        (axes[0], "episode_tpr", "episode TPR (failures detected by t_f)"),
        (axes[1], "median_lead_steps", "median lead time (steps before t_f)"),
    ):
        sc = ax.scatter(fpr, [r[key] for r in rows], c=dh, cmap="viridis", s=14)
        for (name, row), marker in zip((marked or {}).items(), ("*", "D")):
            if row is not None:
                ax.scatter(
                    row["episode_fpr"],
                    row[key],
                    marker=marker,
                    s=120,
                    facecolor="none",
                    edgecolor="red",
                    label=f"{name} (delta_high {row['delta_high']})",
                )
        if max_fpr is not None:
            ax.axvline(max_fpr, color="grey", linestyle="--", linewidth=1)
        ax.set_xlabel("episode FPR (successes that alarm)")
        ax.set_ylabel(label)
    if marked:
        axes[0].legend(fontsize=7, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.colorbar(sc, ax=axes[1], label="delta_high")
    return save_figure(fig, path)


def plot_training(rows: list[dict], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    epochs = [r["epoch"] for r in rows]
    for key in rows[0]:
        if key.endswith("loss"):
            ax.plot(epochs, [r[key] for r in rows], ("-" if key.startswith("train") else "--"), label=key)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    return save_figure(fig, path)
