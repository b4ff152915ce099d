"""The Markdown of a Phase 1 run: ``RUN/summary.md`` from its metrics.json, and Table 3 of the ablation."""

from __future__ import annotations

from typing import Any

import numpy as np

from vlashield.risk.baselines import BASELINES

__all__ = ["summary_markdown", "table3_markdown"]


def table3_markdown(table: dict[str, dict]) -> str:
    def f(v):
        return "n/a" if v is None or not np.isfinite(v) else f"{v:.3f}"

    lines = [
        "| Run | Losses | Inputs | AUC time-matched | AUC pre-failure | AUC all steps | AP all steps | "
        "TTF r pre-failure | Silhouette |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in table.items():
        inputs = "activations + step" if r["time_input"] else "activations"
        lines.append(
            f"| {name} | {' + '.join(r['losses'])} | {inputs} | {f(r['auc_time_matched'])} | "
            f"{f(r['auc_prefailure'])} | {f(r['auc'])} | {f(r['ap'])} | {f(r['ttf_pearson_prefailure'])} | "
            f"{f(r['silhouette'])} |"
        )
    return "\n".join(lines) + "\n"


def _with_ci(m: dict[str, Any], key: str) -> str:
    """``value [lo, hi]`` of a bootstrapped statistic, or n/a."""
    stat = m.get("intervals", {}).get(key)
    if not stat or stat["value"] is None:
        return "n/a"
    lo, hi = stat["ci95"]
    return f"{stat['value']:.3f} [{lo:.3f}, {hi:.3f}]" if lo is not None else f"{stat['value']:.3f}"


def _rate_with_ci(row: dict[str, Any], key: str) -> str:
    lo, hi = row[f"{key}_ci95"]
    return f"{row[key]:.2f} [{lo:.2f}, {hi:.2f}]"


def summary_markdown(m: dict[str, Any]) -> str:
    """A short human summary of a Phase 1 run's metrics.json: the shield's figures first (pre-failure
    steps, with 95% bootstrap intervals over test episodes), then the all-step figures for reference."""

    def f(key, src=m):
        v = src.get(key)
        return "n/a" if v is None else f"{v:.3f}"

    chosen = (m.get("gate_chosen_on_val") or {}).get("test") or {}
    baselines = "; ".join(
        f"{b} {_with_ci(m, f'{b}.auc_time_matched')} "
        f"(margin {_with_ci(m, f'margin_over_{b}.auc_time_matched')})"
        for b in BASELINES
        if b in m
    )
    head = (
        f"- Risk head ({' + '.join(m.get('losses', []))}; post-failure weight "
        f"{m.get('post_failure_weight')}; step input {m.get('time_input')}): "
        f"**AUC time-matched {_with_ci(m, 'risk_head.auc_time_matched')}**, "
        f"AUC pre-failure {_with_ci(m, 'risk_head.auc_prefailure')}, mean over failure types "
        f"{f('wauc_types_mean')}, AP time-matched {f('ap_time_matched')}; TTF r pre-failure "
        f"{f('ttf_pearson_prefailure')}."
    )
    rule = (m.get("gate_chosen_on_val") or {}).get("fpr_rule")
    limit = (m.get("gate_chosen_on_val") or {}).get("max_episode_fpr")
    calibration = (m.get("calibration") or {}).get("method")
    gate = (
        f"delta_high {chosen['delta_high']}, delta_low {chosen['delta_low']}, K {chosen['exit_steps']}: "
        f"episode TPR {_rate_with_ci(chosen, 'episode_tpr')}, FPR {_rate_with_ci(chosen, 'episode_fpr')}, "
        f"median lead {chosen['median_lead_steps']} steps before t_f."
        if chosen
        else "no setting reaches it on val."
    )
    lines = [
        "# Phase 1 summary",
        "",
        f"Dataset `{m.get('dataset')}` (policy {m.get('policy_fingerprint')}). Every choice on the "
        "validation split; figures on the test split, [95% bootstrap interval over test episodes].",
        "",
        f"- Injection site: **{m['injection_site']['site']}** - {m['injection_site']['reason']}.",
        head,
        f"- Baselines, AUC time-matched (the head's margin over each): {baselines}.",
        f"- Calibration: {calibration} map, chosen and fitted on the val steps "
        f"the head is trained on; ECE after {_with_ci(m, 'ece_after.all')} on all steps, "
        f"{_with_ci(m, 'ece_after.prefailure')} on pre-failure steps; Brier {f('brier_after')}.",
        f"- Gate chosen on val at episode FPR <= {limit} ({rule}), on test: {gate}",
        "- All steps, for reference (they reward detecting failures after t_f, and the clock): "
        f"AUC {f('auc')}, AP {f('ap')}; the clock alone {f('auc', m.get('clock', {}))}.",
        "",
        "Figures: figure2_probe_auc.png, figure3_lda.png, figure5_reliability.png, figure6_gate_sweep.png "
        "(the test sweep, a figure only), training_curves.png. Per-step test predictions of every model: "
        "predictions.parquet.",
    ]
    return "\n".join(lines) + "\n"
