"""Phase 2 figures as PNG files: conceptor quota by layer and class (Fig. 4), conceptor eigenvalue spectra."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vlashield.risk.plots import plt, save_figure

__all__ = ["plot_conceptor_quota", "plot_potent_spectrum", "plot_residual_norms", "plot_spectra"]


def plot_conceptor_quota(layers: dict[str, dict], steps_per_class: int, path: Path) -> Path:
    """One line per class over the captured layers: quota trace(C) / d of its z-scored states."""
    sites = list(layers)
    classes = list(dict.fromkeys(n for r in layers.values() for n in r["quota"]))
    fig, ax = plt.subplots(figsize=(8.5, 4))
    x = np.arange(len(sites))
    for name in classes:
        style = "k^--" if name == "failure" else ("s-" if name in ("success", "recovery") else "o-")
        ax.plot(x, [layers[s]["quota"].get(name, np.nan) for s in sites], style, label=name)
    ax.set_xticks(x, [s.split(".")[-1] for s in sites])
    ax.set_xlabel("captured layer (" + sites[0].rsplit(".", 1)[0] + ".<k>)")
    ax.set_ylabel("conceptor quota trace(C) / d")
    ax.set_title(
        f"Conceptor eigenvalue mass by layer and class ({steps_per_class} training steps each)", fontsize=10
    )
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return save_figure(fig, path)


def plot_spectra(eigenvalues: dict[str, np.ndarray], site: str, path: Path) -> Path:
    """Each conceptor's eigenvalues at the correction site, largest first."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, s in eigenvalues.items():
        ax.plot(np.arange(1, len(s) + 1), s, label=name)
    ax.set_xlabel("eigenvalue rank (U_k coordinates)")
    ax.set_ylabel("conceptor eigenvalue")
    ax.set_ylim(0, 1)
    ax.set_title(f"Conceptor spectra at {site}", fontsize=10)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_potent_spectrum(eigenvalues: np.ndarray, rank: int, site: str, path: Path) -> Path:
    """Eigenvalues of G = mean J^T J (log scale) and their cumulative share, the potent rank marked."""
    fig, (ax, cum) = plt.subplots(1, 2, figsize=(9, 3.5))
    ranks = np.arange(1, len(eigenvalues) + 1)
    ax.semilogy(ranks, np.maximum(eigenvalues, 1e-16))
    ax.set_xlabel("direction rank")
    ax.set_ylabel("mean |J v|^2")
    cum.plot(ranks, np.cumsum(eigenvalues) / max(eigenvalues.sum(), 1e-300))
    cum.set_xlabel("directions kept")
    cum.set_ylabel("share of trace(G)")
    for a in (ax, cum):
        a.axvline(rank, color="grey", linestyle="--", linewidth=1)
    fig.suptitle(
        f"Potent space of {site}: {rank} of {len(eigenvalues)} directions reach the action", fontsize=10
    )
    return save_figure(fig, path)


def plot_residual_norms(norms: dict[str, np.ndarray], val, corrector, path: Path) -> Path:
    """Histograms of each role's bounded residual norm |U_k f| over validation states, with the
    conceptor targets' norms for reference (activation units)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    target = np.linalg.norm(corrector.subspace.lift(val.target), axis=1)
    top = max([target.max(), *(n.max() for n in norms.values())])
    bins = np.linspace(0, top, 40).tolist()
    ax.hist(target, bins=bins, histtype="step", color="k", linestyle="--", label="conceptor target")
    for role, n in norms.items():
        ax.hist(n, bins=bins, histtype="step", label=role)
    ax.set_xlabel("|U_k f| on validation states heading into failure (activation units)")
    ax.set_ylabel("states")
    ax.legend(fontsize=8)
    return save_figure(fig, path)
