"""Phase 1 and 1b end to end, one function per command: probe, train, calibrate, sweep, baselines,
intervals, ablate, select (their Markdown in :mod:`vlashield.risk.summary`).

Every function reads a split rollout dataset (``vla-shield dataset split``), writes its artifacts into a
run folder, and merges its figures into ``RUN/metrics.json`` (keys: docs/risk.md). **Every choice is made
on the validation split** - the checkpoint, the calibration map, the injection site, the best probe site,
each baseline's setting from its grid, the head variant (:func:`run_selection`), the conformal bands and
the gate's operating point - and the **test** split only reports, once, for the chosen setting (the
test-split gate sweep is kept as a figure, labelled as such). Test predictions of every model are stored
(``predictions.parquet``) and :func:`run_intervals` puts bootstrap intervals on them.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from vlashield.config import config_from_dict, config_to_dict
from vlashield.io import atomic_write_text, json_ready, update_metrics, write_json
from vlashield.risk import plots
from vlashield.risk.baselines import (
    BASELINE_GRIDS,
    BASELINES,
    LEARNED,
    ClockBaseline,
    ContextBaseline,
    LinearProbeDetector,
    safe_factory,
    tune,
    val_auc_time_matched,
)
from vlashield.risk.calibration import TemperatureScaler, choose_calibrator
from vlashield.risk.conformal import FunctionalConformalBand
from vlashield.risk.data import StepData, cached_splits
from vlashield.risk.gate import best_at_fpr, bound_reachable, sweep_gate
from vlashield.risk.metrics import (
    brier,
    ece,
    episode_detection,
    fast_auc,
    prefailure_mask,
    reliability,
    score_metrics,
    shield_metrics,
    silhouette,
    time_matched,
    ttf_pearson,
)
from vlashield.risk.model import RiskHead
from vlashield.risk.predictions import read_predictions, write_predictions
from vlashield.risk.probes import choose_injection_site, lda_projection, probe_layers
from vlashield.risk.summary import summary_markdown, table3_markdown
from vlashield.risk.training import RiskTrainConfig, load_risk_head, predict, save_risk_head, train_risk_head
from vlashield.rollout.dataset import RolloutDataset
from vlashield.stats import episode_bootstrap

__all__ = [
    "ABLATION_RUNS",
    "HEAD_VARIANTS",
    "evaluate_head",
    "run_ablation",
    "run_baselines",
    "run_calibrate",
    "run_intervals",
    "run_phase1",
    "run_probe",
    "run_selection",
    "run_sweep",
    "run_train",
    "with_variant",
]

# The paper's Table 3 (which losses each run trains with; the default head reads activations only, as
# the paper's), plus Run C with the episode step as an extra input.
ABLATION_RUNS: dict[str, dict[str, Any]] = {
    "A": {"losses": ("bce",)},
    "B": {"losses": ("bce", "ttf")},
    "C": {"losses": ("bce", "ttf", "ntxent")},
    "D": {"losses": ("ntxent",)},
    "C+step": {"losses": ("bce", "ttf", "ntxent"), "time_input": True},
}


# The head variants judged on validation by auc_time_matched (:func:`run_selection`): whether the loss
# sees the steps after failure, and whether the head reads the episode step.
HEAD_VARIANTS: dict[str, dict[str, Any]] = {
    "all-steps": {"post_failure_weight": 1.0, "time_input": True},
    "mask-post-failure": {"post_failure_weight": 0.0, "time_input": True},
    "all-steps-no-step": {"post_failure_weight": 1.0, "time_input": False},
    "mask-post-failure-no-step": {"post_failure_weight": 0.0, "time_input": False},
}


def run_probe(dataset: RolloutDataset, run: str | Path) -> dict[str, Any]:
    """Per-layer, per-failure-type probe AUC (Fig. 2), the injection site, LDA of that site (Fig. 3)."""
    run = Path(run)
    train, val, test = cached_splits(dataset, "train", "val", "test")
    probes = probe_layers(train, {"val": val, "test": test})
    choice = choose_injection_site(probes)
    plots.plot_probe_auc(probes, run / "figure2_probe_auc.png")
    lda = lda_projection(test, choice["site"])
    plots.plot_lda(lda["coords"], lda["labels"], choice["site"], run / "figure3_lda.png")
    best_probe = max(probes, key=lambda s: np.nan_to_num(probes[s]["val"]["all"], nan=-1.0))
    return update_metrics(
        run,
        {
            "probes": probes,
            "injection_site": choice,
            "probe_best": {
                "site": best_probe,
                "chosen_on": "val",
                "val_wauc": probes[best_probe]["val"]["all"],
                "wauc": probes[best_probe]["test"]["all"],
            },
        },
    )


def _shield_metrics(score: np.ndarray, data: StepData) -> dict[str, Any]:
    return shield_metrics(score, data.y, data.failure_type, data.step, data.per_step("t_f"), data.episode)


def evaluate_head(head: RiskHead, data: StepData) -> dict[str, Any]:
    """Metrics of a risk head on ``data``: over all steps auc, wauc, ap, per-type AUC, ttf_pearson,
    silhouette of z_t; on pre-failure steps the shield metrics (metrics.shield_metrics) and
    ``ttf_pearson_prefailure``."""
    out = predict(head, data)
    metrics = score_metrics(out["logit"], data.y, data.failure_type)
    metrics |= _shield_metrics(out["logit"], data)
    pre = prefailure_mask(data.step, data.per_step("t_f"))
    metrics["ttf_pearson"] = ttf_pearson(out["ttf"], data.ttf)
    metrics["ttf_pearson_prefailure"] = ttf_pearson(out["ttf"][pre], data.ttf[pre])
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
    train, val, test = cached_splits(dataset, "train", "val", "test")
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
            "post_failure_weight": cfg.post_failure_weight,
            "time_input": cfg.head.time_input,
            "epochs": len(rows),
            "val_auc_time_matched": val_auc_time_matched(predict(head, val)["logit"], val),
            **metrics,
        },
    )


def _load(run: Path, dataset: RolloutDataset) -> RiskHead:
    return load_risk_head(run, policy_fingerprint=dataset.manifest["policy_fingerprint"])


def run_calibrate(dataset: RolloutDataset, run: str | Path) -> dict[str, Any]:
    """The calibration map, chosen and fitted on the validation steps the head is trained on (those with
    loss weight > 0: all steps, or only those up to t_f when ``post_failure_weight`` is 0); ECE (15 bins)
    and Brier on test before (sigmoid of the logit) and after, on all and on pre-failure steps (Fig. 5).

    A map of a score that does not know t_f cannot be calibrated both on all steps and on the steps up
    to t_f unless the score puts every post-failure step above the pre-failure ones, so it is fitted where
    the head was: for a head trained up to t_f, where the shield can still act."""
    run = Path(run)
    head = _load(run, dataset)
    head.calibration = None
    val, test = cached_splits(dataset, "val", "test")
    trained_on = val.loss_weights(_run_config(run).post_failure_weight) > 0
    val_logits = predict(head, val)["logit"][trained_on]
    head.calibration, cv_ece = choose_calibrator(
        val_logits, val.y[trained_on], val.per_step("id")[trained_on]
    )
    logits = predict(head, test)["logit"]
    p_before, p_after = 1 / (1 + np.exp(-logits)), head.calibrated(logits)
    save_risk_head(head, run)
    pre = prefailure_mask(test.step, test.per_step("t_f"))
    figures: dict[str, Any] = {
        "calibration": {
            "method": head.calibration.method,
            "fitted_on": "val steps with loss weight > 0",
            "val_steps": int(trained_on.sum()),
            "val_ece_cross_fitted": cv_ece,
        },
        "temperature": TemperatureScaler().fit(val_logits, val.y[trained_on]).temperature_,
        "ece_before": ece(p_before, test.y),
        "ece_after": ece(p_after, test.y),
        "brier_before": brier(p_before, test.y),
        "brier_after": brier(p_after, test.y),
        "ece_before_prefailure": ece(p_before[pre], test.y[pre]),
        "ece_after_prefailure": ece(p_after[pre], test.y[pre]),
        "brier_after_prefailure": brier(p_after[pre], test.y[pre]),
    }
    plots.plot_reliability(
        {
            "pre-failure test steps (where the gate acts)": (
                reliability(p_before[pre], test.y[pre]),
                reliability(p_after[pre], test.y[pre]),
                figures["ece_before_prefailure"],
                figures["ece_after_prefailure"],
            ),
            "all test steps": (
                reliability(p_before, test.y),
                reliability(p_after, test.y),
                figures["ece_before"],
                figures["ece_after"],
            ),
        },
        run / "figure5_reliability.png",
    )
    return update_metrics(run, figures)


def _sweep(head: RiskHead, data: StepData) -> list[dict]:
    p = predict(head, data)["p"]
    failed, t_f = data.episode_outcomes()
    return sweep_gate(p, data.y, data.episode_slices(), failed, t_f)


def run_sweep(dataset: RolloutDataset, run: str | Path, max_fpr: float = 0.1) -> dict[str, Any]:
    """Open-loop hysteresis-gate sweep with calibrated risk (Fig. 6, ``gate_sweep.json`` on test,
    ``gate_sweep_val.json`` on val). The operating point is the best setting **on val** whose episode
    FPR's Wilson 95% upper bound is <= ``max_fpr`` (so that the limit still holds on new episodes), or
    whose point FPR is, where val holds too few successes for any bound to get there (``fpr_rule``);
    its test row is the reported figure (``gate_chosen_on_val``, ``median_lead_steps``). The best
    setting read off the test sweep by the same rule is kept for the figure only
    (``gate_best_on_test_sweep``): it is selected on the episodes it reports."""
    run = Path(run)
    head = _load(run, dataset)
    val, test = cached_splits(dataset, "val", "test")
    rows, val_rows = _sweep(head, test), _sweep(head, val)
    write_json(run / "gate_sweep.json", json_ready(rows))
    write_json(run / "gate_sweep_val.json", json_ready(val_rows))
    val_successes = int((~val.episode_outcomes()[0]).sum())
    bound = bound_reachable(val_successes, max_fpr)
    fpr_rule = "wilson upper bound" if bound else f"point estimate (val has {val_successes} successes)"
    best = best_at_fpr(rows, max_fpr, bound)
    chosen = best_at_fpr(val_rows, max_fpr, bound)
    keys = ("delta_high", "delta_low", "exit_steps")
    on_test = chosen and next(r for r in rows if all(r[k] == chosen[k] for k in keys))
    marked = {"chosen on val": on_test, "best on the test sweep (figure only)": best}
    title = "test-split sweep (the operating point is chosen on val)"
    plots.plot_gate_sweep(rows, run / "figure6_gate_sweep.png", max_fpr, marked, title)
    limit = {"max_episode_fpr": max_fpr, "fpr_rule": fpr_rule}
    return update_metrics(
        run,
        {
            "gate_chosen_on_val": limit | {"val": chosen, "test": on_test},
            "median_lead_steps": None if not on_test else on_test["median_lead_steps"],
            "gate_best_on_test_sweep": limit | {"setting": best},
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
    if len(successes) < 4:
        keys = ("tpr", "fpr", "balanced_accuracy", "detection_time", "lead_steps")
        note = f"conformal band not fitted: {len(successes)} successful validation rollout(s), need 4"
        return res | dict.fromkeys(keys, float("nan")) | {"note": note}
    band = FunctionalConformalBand(alpha, horizon).fit(successes)
    first = np.array([band.first_alarm(scores["test"][sl]) for sl in test.episode_slices()])
    return res | episode_detection(first, failed, t_f) | {"guarantee_holds": bool(band.exact_)}


def _run_config(run: Path) -> RiskTrainConfig:
    """The run's risk-head training config (defaults when the run has none yet)."""
    path = run / "train_config.json"
    return (
        config_from_dict(RiskTrainConfig, json.loads(path.read_text()))
        if path.exists()
        else RiskTrainConfig()
    )


def run_baselines(dataset: RolloutDataset, run: str | Path, alpha: float = 0.1) -> dict[str, Any]:
    """Trivial scores (clock, context), SAFE-style MLP and LSTM on the deepest site and a linear probe on
    the best val probe site, each tuned on val over its grid, with the head's inputs, loss weights, EMA
    and seed (baselines module doc); the risk head beside them through the same conformal bands. Test
    scores go to ``predictions.parquet``."""
    run = Path(run)
    train, val, test = cached_splits(dataset, "train", "val", "test")
    cfg = _run_config(run)
    site = list(dataset.sites)[-1]
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    probe_site = metrics.get("probe_best", {}).get("site", site)
    like_head: dict[str, Any] = {
        "time_input": cfg.head.time_input,
        "post_failure_weight": cfg.post_failure_weight,
    }
    grids: dict[str, Callable[..., Any]] = {
        "safe_mlp": safe_factory("mlp", site, ema_decay=cfg.ema_decay, seed=cfg.seed, **like_head),
        "safe_lstm": safe_factory("lstm", site, ema_decay=cfg.ema_decay, seed=cfg.seed, **like_head),
        "linear_probe": lambda **s: LinearProbeDetector(probe_site, **like_head, **s),
    }
    detectors: dict[str, Any] = {
        "clock": ClockBaseline().fit(train, val),
        "context": ContextBaseline(cfg.seed).fit(train, val),
    }
    results: dict[str, Any] = {"safe_site": site, "probe_site": probe_site, "baseline_tuning": {}}
    for name, make in grids.items():
        detectors[name], results["baseline_tuning"][name] = tune(make, BASELINE_GRIDS[name], train, val)
    for name, detector in detectors.items():
        scores = {"val": detector.score(val), "test": detector.score(test)}
        write_predictions(run, name, test, scores["test"])
        results[name] = _conformal(scores, val, test, alpha) | _shield_metrics(scores["test"], test)
        results[name]["val_auc_time_matched"] = val_auc_time_matched(scores["val"], val)
    results["safe_auc"] = max(results["safe_mlp"]["auc"], results["safe_lstm"]["auc"])
    if (run / "risk_head.safetensors").exists():
        head = _load(run, dataset)
        scores = {"val": predict(head, val)["logit"], "test": predict(head, test)["logit"]}
        results["risk_head_conformal"] = _conformal(scores, val, test, alpha)
        results["auc_margin_over_safe"] = results["risk_head_conformal"]["auc"] - results["safe_auc"]
    return update_metrics(run, results)


def run_intervals(
    dataset: RolloutDataset,
    run: str | Path,
    n_resamples: int = 1000,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Bootstrap intervals over test episodes (stratified by outcome) for every model's
    ``auc_time_matched`` and ``auc_prefailure``, the head's margin over each baseline on both, and the
    head's ECE and Brier on all and on pre-failure steps; stores the head's test predictions first.
    Writes ``intervals`` into metrics.json: {statistic: {value, ci95, std}}."""
    run = Path(run)
    (test,) = cached_splits(dataset, "test")
    out = predict(_load(run, dataset), test)
    write_predictions(run, "risk_head", test, out["logit"], out["p"])
    preds = read_predictions(run)
    head = preds["risk_head"]
    y, step, pre = head["y"], head["step"], prefailure_mask(head["step"], head["t_f"])
    others = [m for m in BASELINES if m in preds]

    def statistic(index: np.ndarray) -> dict[str, float]:
        i = index[pre[index]]
        stats = {}
        for model, cols in preds.items():
            stats[f"{model}.auc_time_matched"] = time_matched(cols["score"][i], y[i], step[i], with_ap=False)[
                "auc"
            ]
            stats[f"{model}.auc_prefailure"] = fast_auc(y[i], cols["score"][i])
        for model in others:
            for key in ("auc_time_matched", "auc_prefailure"):
                stats[f"margin_over_{model}.{key}"] = stats[f"risk_head.{key}"] - stats[f"{model}.{key}"]
        for name, sel in (("all", index), ("prefailure", i)):
            stats[f"ece_after.{name}"] = ece(head["p"][sel], y[sel])
            stats[f"brier_after.{name}"] = brier(head["p"][sel], y[sel])
        return stats

    failed = np.array([not e["success"] for e in test.episodes])
    boot = episode_bootstrap(statistic, test.episode_slices(), failed, n_resamples, seed, progress=progress)
    learned = [m for m in LEARNED if m in preds]
    best = max(learned, key=lambda m: boot[f"{m}.auc_time_matched"]["value"]) if learned else None
    return update_metrics(
        run,
        {
            "intervals": boot,
            "intervals_config": {"n_resamples": n_resamples, "seed": seed, "unit": "test episode"},
            "best_learned_baseline": best,
        },
    )


def run_selection(
    dataset: RolloutDataset,
    out: str | Path,
    cfg: RiskTrainConfig | None = None,
    variants: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Train every head variant (default :data:`HEAD_VARIANTS`) into ``OUT/<name>/`` and keep the one with
    the best **validation** ``auc_time_matched``; ``OUT/selection.json`` has every variant's figure and the
    winner, whose config is returned under ``config``."""
    out = Path(out)
    cfg = cfg or RiskTrainConfig()
    table = {}
    for name, spec in (variants or HEAD_VARIANTS).items():
        variant_cfg = with_variant(cfg, spec)
        m = run_train(dataset, out / name, variant_cfg)
        table[name] = {"spec": spec, "val_auc_time_matched": m["val_auc_time_matched"], "epochs": m["epochs"]}
    chosen = max(table, key=lambda k: np.nan_to_num(table[k]["val_auc_time_matched"], nan=-1.0))
    result = {"variants": table, "chosen": chosen, "chosen_on": "val auc_time_matched"}
    write_json(out / "selection.json", json_ready(result))
    return result | {"config": with_variant(cfg, table[chosen]["spec"])}


def with_variant(cfg: RiskTrainConfig, spec: dict[str, Any]) -> RiskTrainConfig:
    """``cfg`` with a variant's head fields (``time_input``, ``causal``) and training fields applied."""
    head_fields = {f.name for f in dataclasses.fields(cfg.head)}
    head_changes = {k: v for k, v in spec.items() if k in head_fields}
    train_changes = {k: v for k, v in spec.items() if k not in head_fields}
    return dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, **head_changes), **train_changes)


def run_ablation(
    dataset: RolloutDataset,
    out: str | Path,
    cfg: RiskTrainConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict]:
    """The paper's Runs A-D and C with the step input, on one split and seed: ``OUT/run_<X>/`` each,
    Table 3 in ``OUT/table3.json``."""
    out = Path(out)
    cfg = cfg or RiskTrainConfig()
    table = {}
    for name, spec in ABLATION_RUNS.items():
        if progress is not None:
            progress(name)
        run_cfg = with_variant(cfg, spec)
        m = run_train(dataset, out / f"run_{name}", run_cfg)
        keys = ("losses", "time_input", "auc_time_matched", "auc_prefailure", "wauc", "ap", "ttf_pearson")
        table[name] = {k: m[k] for k in (*keys, "ttf_pearson_prefailure", "silhouette", "auc")}
    write_json(out / "table3.json", json_ready(table))
    atomic_write_text(out / "table3.md", table3_markdown(table))
    return table


def too_small_for_phase1(dataset: RolloutDataset) -> str | None:
    """Why ``dataset``'s splits cannot support Phase 1, or None: train needs a failed and a successful
    episode (probes and the head need both classes), val and test each a failed and two successful ones
    (AUCs need both classes; the conformal bands need successes to calibrate on)."""
    splits = dataset.splits()
    if splits is None:
        return "it has no splits (vla-shield dataset split)"
    outcome = {e["id"]: e["success"] for e in dataset.episodes}
    for name, need in (("train", 1), ("val", 2), ("test", 2)):
        wins = sum(outcome[i] for i in splits[name])
        losses = len(splits[name]) - wins
        if wins < need or losses < 1:
            return (
                f"its {name} split has {wins} successful and {losses} failed episodes "
                f"(needs >= {need} and >= 1)"
            )
    return None


def run_phase1(
    dataset: RolloutDataset,
    run: str | Path,
    cfg: RiskTrainConfig | None = None,
    progress: Callable[[str], None] | None = None,
    epoch_progress: Callable[[int, int], None] | None = None,
    n_resamples: int = 1000,
) -> dict[str, Any]:
    """Probe, train, calibrate, sweep, baselines and intervals into one run folder, then ``summary.md``.

    ``progress(stage name)`` is called as each stage starts, ``epoch_progress(epoch, max)`` during training.
    """
    steps = [
        ("probes", lambda: run_probe(dataset, run)),
        ("risk head", lambda: run_train(dataset, run, cfg, epoch_progress)),
        ("calibration", lambda: run_calibrate(dataset, run)),
        ("gate sweep", lambda: run_sweep(dataset, run)),
        ("baselines", lambda: run_baselines(dataset, run)),
        ("intervals", lambda: run_intervals(dataset, run, n_resamples)),
    ]
    metrics: dict[str, Any] = {}
    for name, step in steps:
        if progress is not None:
            progress(name)
        metrics = step()
    update_metrics(run, {"config": config_to_dict(cfg or RiskTrainConfig())})
    atomic_write_text(Path(run) / "summary.md", summary_markdown(metrics))
    return metrics
