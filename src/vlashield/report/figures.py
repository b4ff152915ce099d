"""The report's closed-loop figures, drawn from stored pairs: the forest plot of Delta SR and the gate's
trace on selected pairs. Phase 1/2 figures are drawn by their stages (``phase1/figure*.png``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["forest_plot", "gate_trace_plot", "select_pairs"]


def _save(fig, path: str | Path) -> Path:
    """Lay out, write (110 dpi PNG, folders made) and close ``fig``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def forest_plot(arms: dict[str, list[dict[str, Any]]], path: str | Path) -> Path:
    """Delta SR with its paired 95% interval per (task, family) row and per family over tasks, one
    marker per arm; ``arms`` = arm -> closed_loop.json rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(arms.values()))
    labels = [f"{r['perturbation']} | {r['task']}" for r in first]
    fig, ax = plt.subplots(figsize=(7.5, 0.28 * len(labels) + 1.4))
    offsets = np.linspace(-0.2, 0.2, len(arms)) if len(arms) > 1 else [0.0]
    for (arm, rows), dy in zip(arms.items(), offsets):
        by_label = {f"{r['perturbation']} | {r['task']}": r for r in rows}
        ys, xs, lo, hi = [], [], [], []
        for i, label in enumerate(labels):
            r = by_label.get(label)
            if r is None:
                continue
            ys.append(len(labels) - 1 - i + dy)
            xs.append(r["delta_sr"])
            lo.append(r["delta_sr"] - r["delta_ci95"][0])
            hi.append(r["delta_ci95"][1] - r["delta_sr"])
        ax.errorbar(xs, ys, xerr=[lo, hi], fmt="o", ms=4, capsize=2, label=arm)
    for i, label in enumerate(labels):
        if label.endswith("| all"):
            ax.axhspan(len(labels) - 1.5 - i, len(labels) - 0.5 - i, color="0.92", zorder=0)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(range(len(labels)), labels[::-1], fontsize=7)
    ax.set_xlabel("Delta SR (shield - base), paired 95% interval")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def select_pairs(pairs: list[dict[str, Any]], n: int) -> list[tuple[str, dict[str, Any]]]:
    """Up to ``n`` pairs worth looking at, each with why: rescues, then harms, then one triggered pair of
    each family (a failure the base run had first), in seed order."""
    chosen: list[tuple[str, dict[str, Any]]] = []
    seen = set()

    def take(why, candidates):
        for p in candidates:
            key = (p["task"], p["family"], p["seed"])
            if len(chosen) < n and key not in seen:
                seen.add(key)
                chosen.append((why, p))

    ordered = sorted(pairs, key=lambda p: (p["family"], p["task"], p["seed"]))
    take("rescue", [p for p in ordered if p["shield_success"] and not p["base"]["success"]])
    take("harm", [p for p in ordered if p["base"]["success"] and not p["shield_success"]])
    for family in dict.fromkeys(p["family"] for p in ordered):
        in_family = [p for p in ordered if p["family"] == family]
        triggered = [p for p in in_family if p["entries"]]
        take(f"{family}", sorted(triggered, key=lambda p: p["base"]["success"])[:1] or in_family[:1])
    return chosen


def gate_trace_plot(
    selected: list[tuple[str, dict[str, Any]]], gate: dict[str, Any], path: str | Path
) -> Path:
    """p_t of the shield arm per step for each selected pair, the gate's thresholds, the steps it acted
    on (shaded) and the base run's failure point t_f (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(selected), 1)
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 1.35 * n + 0.6), sharex=True, squeeze=False)
    for ax, (why, pair) in zip(axes[:, 0], selected):
        risk = np.array([np.nan if v is None else v for v in pair.get("risk", [])], dtype=float)
        acted = np.array([c == "1" for c in pair.get("acted", "")], dtype=bool)
        t = np.arange(len(risk))
        ax.plot(t, risk, lw=1.0, color="C0")
        for level, style in ((gate["delta_high"], "-"), (gate["delta_low"], ":")):
            ax.axhline(level, color="C3", lw=0.8, ls=style)
        if acted.any():
            ax.fill_between(t, 0, 1, where=acted[: len(t)], color="C1", alpha=0.25, step="mid", lw=0)
        if pair["base"]["t_f"] >= 0:
            ax.axvline(pair["base"]["t_f"], color="k", ls="--", lw=0.8)
        ok = {True: "ok", False: "fail"}
        outcome = f"base {ok[pair['base']['success']]}, shield {ok[pair['shield_success']]}"
        ax.set_title(f"{why}: {pair['task']} {pair['family']} seed {pair['seed']} ({outcome})", fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_ylabel("p_t", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[-1, 0].set_xlabel("control step")
    return _save(fig, path)
