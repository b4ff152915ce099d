"""Phase 1 and 1b end to end, one function per command: probe, train, calibrate, sweep, baselines, ablate.

Every function reads a split rollout dataset (``vla-shield dataset split``), writes its artifacts into a
run folder, and merges its figures into ``RUN/metrics.json`` (keys: docs/risk.md). Everything reported
is computed on the **test** split; the validation split early-stops training, fits the temperature,
chooses the injection layer and calibrates the conformal bands.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from vlashield.config import atomic_write_text, config_to_dict
from vlashield.risk import plots
from vlashield.risk.baselines import SafeDetector
from vlashield.risk.calibration import TemperatureScaler
from vlashield.risk.conformal import FunctionalConformalBand
from vlashield.risk.data import StepData, load_split
from vlashield.risk.gate import best_at_fpr, sweep_gate
from vlashield.risk.metrics import (
    brier,
    ece,
    episode_detection,
    reliability,
    score_metrics,
    silhouette,
    ttf_pearson,
)
from vlashield.risk.model import RiskHead
from vlashield.risk.probes import choose_injection_site, lda_projection, probe_layers
from vlashield.risk.training import RiskTrainConfig, load_risk_head, predict, save_risk_head, train_risk_head
from vlashield.rollout.dataset import RolloutDataset

__all__ = [
    "ABLATION_RUNS",
    "evaluate_head",
    "run_ablation",
    "run_baselines",
    "run_calibrate",
    "run_phase1",
    "run_probe",
    "run_sweep",
    "run_train",
    "update_metrics",
]

# The paper's Table 3 (which losses each run trains with), plus Run C without the episode-step input:
# the paper's own head, which reads activations only.
ABLATION_RUNS: dict[str, dict[str, Any]] = {
    "A": {"losses": ("bce",)},
    "B": {"losses": ("bce", "ttf")},
    "C": {"losses": ("bce", "ttf", "ntxent")},
    "D": {"losses": ("ntxent",)},
    "C-no-time": {"losses": ("bce", "ttf", "ntxent"), "time_input": False},
}


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.floating, float)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def update_metrics(run: str | Path, updates: dict[str, Any]) -> dict[str, Any]:
    """Merge ``updates`` into ``RUN/metrics.json`` (atomically); returns the merged dict."""
    path = Path(run) / "metrics.json"
    metrics = json.loads(path.read_text()) if path.exists() else {}
    metrics.update(_json_ready(updates))
    atomic_write_text(path, json.dumps(metrics, indent=2) + "\n")
    return metrics


# Splits read so far, per dataset object and split membership: the stages of one run (and the four
# ablation runs) read each split from disk once. Keyed by the episode ids, so a re-split is re-read.
_LOADED: weakref.WeakKeyDictionary[RolloutDataset, dict[tuple, StepData]] = weakref.WeakKeyDictionary()


def _splits(dataset: RolloutDataset, *names: str) -> list[StepData]:
    splits = dataset.splits() or {}
    cache = _LOADED.setdefault(dataset, {})
    out = []
    for name in names:
        key = (name, tuple(splits.get(name, ())))
        if key not in cache:
            cache[key] = load_split(dataset, name)
        out.append(cache[key])
    return out


def run_probe(dataset: RolloutDataset, run: str | Path) -> dict[str, Any]:
    """Per-layer, per-failure-type probe AUC (Fig. 2), the injection site, LDA of that site (Fig. 3)."""
    run = Path(run)
    train, val, test = _splits(dataset, "train", "val", "test")
    probes = probe_layers(train, {"val": val, "test": test})
    choice = choose_injection_site(probes)
    plots.plot_probe_auc(probes, run / "figure2_probe_auc.png")
    lda = lda_projection(test, choice["site"])
    plots.plot_lda(lda["coords"], lda["labels"], choice["site"], run / "figure3_lda.png")
    best_probe = max(probes, key=lambda s: probes[s]["test"]["all"])
    return update_metrics(
        run,
        {
            "probes": probes,
            "injection_site": choice,
            "probe_best": {"site": best_probe, "wauc": probes[best_probe]["test"]["all"]},
        },
    )


def evaluate_head(head: RiskHead, data: StepData) -> dict[str, Any]:
    """Test metrics of a risk head: auc, wauc, ap, per-type AUC, ttf_pearson, silhouette of z_t."""
    out = predict(head, data)
    metrics = score_metrics(out["logit"], data.y, data.failure_type)
    metrics["ttf_pearson"] = ttf_pearson(out["ttf"], data.ttf)
    metrics["silhouette"] = silhouette(out["z"], data.failure_type)
    return metrics


def run_train(
    dataset: RolloutDataset,
    run: str | Path,
    cfg: RiskTrainConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Train the risk head (early-stopped on val), evaluate it on test, plot its curves."""
    run = Path(run)
    cfg = cfg or RiskTrainConfig()
    horizon = dataset.manifest["config"]["labels"]["horizon"]
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, horizon=horizon))
    train, val, test = _splits(dataset, "train", "val", "test")
    head = train_risk_head(
        cfg, train, val, run, policy_fingerprint=dataset.manifest["policy_fingerprint"], progress=progress
    )
    with (run / "train_log.csv").open() as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    plots.plot_training(rows, run / "training_curves.png")
    metrics = evaluate_head(head, test)
    return update_metrics(
        run,
        {
            "dataset": str(dataset.path),
            "policy_fingerprint": dataset.manifest["policy_fingerprint"],
            "losses": list(cfg.losses),
            "epochs": len(rows),
            **metrics,
        },
    )


def _load(run: Path, dataset: RolloutDataset) -> RiskHead:
    return load_risk_head(run, policy_fingerprint=dataset.manifest["policy_fingerprint"])


def run_calibrate(dataset: RolloutDataset, run: str | Path) -> dict[str, Any]:
    """Temperature scaling on val; ECE (15 bins) and Brier on test before and after (Fig. 5)."""
    run = Path(run)
    head = _load(run, dataset)
    head.temperature.fill_(1.0)
    val, test = _splits(dataset, "val", "test")
    scaler = TemperatureScaler().fit(predict(head, val)["logit"], val.y)
    logits = predict(head, test)["logit"]
    p_before, p_after = 1 / (1 + np.exp(-logits)), scaler.predict_proba(logits)
    head.temperature.fill_(scaler.temperature_)
    save_risk_head(head, run)
    figures = {
        "temperature": scaler.temperature_,
        "ece_before": ece(p_before, test.y),
        "ece_after": ece(p_after, test.y),
        "brier_before": brier(p_before, test.y),
        "brier_after": brier(p_after, test.y),
        "nll_before": TemperatureScaler.nll(logits, test.y),
        "nll_after": TemperatureScaler.nll(logits, test.y, scaler.temperature_),
    }
    plots.plot_reliability(
        reliability(p_before, test.y),
        reliability(p_after, test.y),
        run / "figure5_reliability.png",
        figures["ece_before"],
        figures["ece_after"],
    )
    return update_metrics(run, figures)


def _sweep(head: RiskHead, data: StepData) -> list[dict]:
    p = predict(head, data)["p"]
    failed, t_f = data.episode_outcomes()
    return sweep_gate(p, data.y, data.episode_slices(), failed, t_f)


def run_sweep(dataset: RolloutDataset, run: str | Path, max_fpr: float = 0.1) -> dict[str, Any]:
    """Open-loop hysteresis-gate sweep on test with calibrated risk (Fig. 6, ``gate_sweep.json``): the
    best setting at episode FPR <= ``max_fpr`` read off the test sweep, and the one a deployment would
    take, chosen the same way on val, with its test figures."""
    run = Path(run)
    head = _load(run, dataset)
    val, test = _splits(dataset, "val", "test")
    rows = _sweep(head, test)
    atomic_write_text(run / "gate_sweep.json", json.dumps(_json_ready(rows), indent=2) + "\n")
    best = best_at_fpr(rows, max_fpr)
    chosen = best_at_fpr(_sweep(head, val), max_fpr)
    keys = ("delta_high", "delta_low", "exit_steps")
    on_test = chosen and next(r for r in rows if all(r[k] == chosen[k] for k in keys))
    marked = {"best on test": best, "chosen on val": on_test}
    plots.plot_gate_sweep(rows, run / "figure6_gate_sweep.png", max_fpr, marked)
    return update_metrics(
        run,
        {
            "gate_at_fpr": {"max_episode_fpr": max_fpr, "setting": best},
            "median_lead_steps": None if best is None else best["median_lead_steps"],
            "gate_chosen_on_val": {"max_episode_fpr": max_fpr, "val": chosen, "test": on_test},
        },
    )


def _conformal(scores: dict[str, np.ndarray], val: StepData, test: StepData, alpha: float) -> dict:
    """Step AUC on test, and episode-level detection through a functional band fitted on val successes
    (episode figures are NaN, with a ``note``, when val has fewer than two successful rollouts)."""
    failed, t_f = test.episode_outcomes()
    maxima = np.array([scores["test"][sl].max() for sl in test.episode_slices()])
    both = failed.any() and (~failed).any()
    res = {
        "auc": score_metrics(scores["test"], test.y, test.failure_type)["auc"],
        "episode_auc": float(roc_auc_score(failed, maxima)) if both else float("nan"),
        "alpha": alpha,
    }
    horizon = max(int(e["length"]) for e in [*val.episodes, *test.episodes])
    failed_val, _ = val.episode_outcomes()
    successes = [scores["val"][sl] for sl, f in zip(val.episode_slices(), failed_val) if not f]
    if len(successes) < 2:
        keys = ("tpr", "fpr", "balanced_accuracy", "detection_time", "lead_steps")
        note = f"conformal band not fitted: {len(successes)} successful validation rollout(s), need 2"
        return res | dict.fromkeys(keys, float("nan")) | {"note": note}
    band = FunctionalConformalBand(alpha, horizon).fit(successes)
    first = np.array([band.first_alarm(scores["test"][sl]) for sl in test.episode_slices()])
    return res | episode_detection(first, failed, t_f)


def run_baselines(
    dataset: RolloutDataset, run: str | Path, alpha: float = 0.1, seed: int = 0
) -> dict[str, Any]:
    """SAFE-style MLP and LSTM on the deepest site, and the risk head, through the same conformal bands."""
    run = Path(run)
    train, val, test = _splits(dataset, "train", "val", "test")
    site = list(dataset.sites)[-1]
    results: dict[str, Any] = {"safe_site": site}
    for kind in ("mlp", "lstm"):
        detector = SafeDetector(kind, site, seed=seed).fit(train, val)
        scores = {"val": detector.score(val), "test": detector.score(test)}
        results[f"safe_{kind}"] = _conformal(scores, val, test, alpha)
    results["safe_auc"] = max(results["safe_mlp"]["auc"], results["safe_lstm"]["auc"])
    if (run / "risk_head.safetensors").exists():
        head = _load(run, dataset)
        scores = {"val": predict(head, val)["logit"], "test": predict(head, test)["logit"]}
        results["risk_head_conformal"] = _conformal(scores, val, test, alpha)
        results["auc_margin_over_safe"] = results["risk_head_conformal"]["auc"] - results["safe_auc"]
    return update_metrics(run, results)


def run_ablation(
    dataset: RolloutDataset,
    out: str | Path,
    cfg: RiskTrainConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict]:
    """The paper's Runs A-D and C without the step input, on one split and seed: ``OUT/run_<X>/`` each,
    Table 3 in ``OUT/table3.json``."""
    out = Path(out)
    cfg = cfg or RiskTrainConfig()
    table = {}
    for name, spec in ABLATION_RUNS.items():
        if progress is not None:
            progress(name)
        time_input = spec.get("time_input", cfg.head.time_input)
        run_cfg = dataclasses.replace(
            cfg, losses=spec["losses"], head=dataclasses.replace(cfg.head, time_input=time_input)
        )
        m = run_train(dataset, out / f"run_{name}", run_cfg)
        table[name] = {k: m[k] for k in ("losses", "wauc", "ap", "ttf_pearson", "silhouette", "auc")}
        table[name]["time_input"] = time_input
    atomic_write_text(out / "table3.json", json.dumps(_json_ready(table), indent=2) + "\n")
    atomic_write_text(out / "table3.md", table3_markdown(table))
    return table


def table3_markdown(table: dict[str, dict]) -> str:
    def f(v):
        return "n/a" if v is None or not np.isfinite(v) else f"{v:.3f}"

    lines = ["| Run | Losses | Inputs | wAUC | AP | TTF r | Silhouette |", "|---|---|---|---|---|---|---|"]
    for name, r in table.items():
        inputs = "activations + step" if r["time_input"] else "activations"
        lines.append(
            f"| {name} | {' + '.join(r['losses'])} | {inputs} | {f(r['wauc'])} | {f(r['ap'])} | "
            f"{f(r['ttf_pearson'])} | {f(r['silhouette'])} |"
        )
    return "\n".join(lines) + "\n"


def too_small_for_phase1(dataset: RolloutDataset) -> str | None:
    """Why ``dataset``'s splits cannot support Phase 1, or None: val and test each need a failed and two
    successful episodes (AUCs need both classes; the conformal bands need successes to calibrate on)."""
    splits = dataset.splits()
    if splits is None:
        return "it has no splits (vla-shield dataset split)"
    outcome = {e["id"]: e["success"] for e in dataset.episodes}
    for name in ("val", "test"):
        wins = sum(outcome[i] for i in splits[name])
        losses = len(splits[name]) - wins
        if wins < 2 or losses < 1:
            return (
                f"its {name} split has {wins} successful and {losses} failed episodes (needs >= 2 and >= 1)"
            )
    return None


def run_phase1(
    dataset: RolloutDataset,
    run: str | Path,
    cfg: RiskTrainConfig | None = None,
    progress: Callable[[str], None] | None = None,
    epoch_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Probe, train, calibrate, sweep and baselines into one run folder, then ``summary.md``.

    ``progress(stage name)`` is called as each stage starts, ``epoch_progress(epoch, max)`` during training.
    """
    steps = [
        ("probes", lambda: run_probe(dataset, run)),
        ("risk head", lambda: run_train(dataset, run, cfg, epoch_progress)),
        ("calibration", lambda: run_calibrate(dataset, run)),
        ("gate sweep", lambda: run_sweep(dataset, run)),
        ("baselines", lambda: run_baselines(dataset, run)),
    ]
    metrics: dict[str, Any] = {}
    for name, step in steps:
        if progress is not None:
            progress(name)
        metrics = step()
    update_metrics(run, {"config": config_to_dict(cfg or RiskTrainConfig())})
    atomic_write_text(Path(run) / "summary.md", summary_markdown(metrics))
    return metrics


def summary_markdown(m: dict[str, Any]) -> str:
    """A short human summary of a Phase 1 run's metrics.json."""

    def f(key, src=m):
        v = src.get(key)
        return "n/a" if v is None else f"{v:.3f}"

    gate = (m.get("gate_at_fpr") or {}).get("setting") or {}
    chosen = (m.get("gate_chosen_on_val") or {}).get("test") or {}
    lines = [
        "# Phase 1 summary",
        "",
        f"Dataset `{m.get('dataset')}` (policy {m.get('policy_fingerprint')}); figures on the test split.",
        "",
        f"- Injection site: **{m['injection_site']['site']}** - {m['injection_site']['reason']}.",
        f"- Risk head ({' + '.join(m.get('losses', []))}): wAUC {f('wauc')}, AUC {f('auc')}, AP {f('ap')}, "
        f"TTF r {f('ttf_pearson')}, silhouette {f('silhouette')}.",
        f"- Calibration: T = {f('temperature')}; ECE {f('ece_before')} -> {f('ece_after')}; "
        f"Brier {f('brier_before')} -> {f('brier_after')}.",
        f"- Gate at episode FPR <= {m.get('gate_at_fpr', {}).get('max_episode_fpr')}: "
        + (
            f"delta_high {gate['delta_high']}, delta_low {gate['delta_low']}, K {gate['exit_steps']}: "
            f"episode TPR {gate['episode_tpr']:.2f}, FPR {gate['episode_fpr']:.2f}, "
            f"median lead {gate['median_lead_steps']} steps."
            if gate
            else "no setting reaches it."
        ),
        "- Gate chosen on val at the same FPR, on test: "
        + (
            f"delta_high {chosen['delta_high']}: episode TPR {chosen['episode_tpr']:.2f}, "
            f"FPR {chosen['episode_fpr']:.2f}, median lead {chosen['median_lead_steps']} steps."
            if chosen
            else "no setting reaches it on val."
        ),
        f"- SAFE-style baselines on `{m.get('safe_site')}`: MLP AUC {f('auc', m.get('safe_mlp', {}))}, "
        f"LSTM AUC {f('auc', m.get('safe_lstm', {}))}; risk head margin {f('auc_margin_over_safe')}.",
        f"- Best single-layer linear probe: {m['probe_best']['site']} wAUC {f('wauc', m['probe_best'])}.",
        "",
        "Figures: figure2_probe_auc.png, figure3_lda.png, figure5_reliability.png, figure6_gate_sweep.png, "
        "training_curves.png.",
    ]
    return "\n".join(lines) + "\n"
