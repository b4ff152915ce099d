"""Phase 1 commands: ``probe``, ``train-risk``, ``select-risk``, ``ablate-risk``, ``calibrate``,
``sweep-gate``, ``baselines``, ``intervals`` and ``phase1`` (all of them in order). Each reads a split
rollout dataset and writes into a run folder: artifacts, PNG figures and ``RUN/metrics.json``
(docs/risk.md)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from vlashield.cli.common import console, out, with_progress


def _weights(value: str) -> dict[str, float]:
    try:
        pairs = [item.split("=") for item in value.split(",") if item]
        return {k.strip(): float(v) for k, v in pairs}
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"weights must look like bce=1,ttf=0.5,ntxent=0.5 ({err})") from err


def _add_training_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="a RiskTrainConfig as YAML or JSON (options below override it)")
    p.add_argument("--weights", type=_weights, help="loss weights, e.g. bce=1,ttf=0.5,ntxent=0.5")
    p.add_argument("--epochs", type=int, help="maximum epochs (early stopping on validation BCE)")
    p.add_argument("--window", type=int, help="steps of activation history W")
    p.add_argument(
        "--step-input",
        action=argparse.BooleanOptionalAction,
        help="also read the episode step (default: activations only, as in the paper; chosen on val)",
    )
    p.add_argument(
        "--post-failure-weight",
        type=float,
        help="loss weight of steps after the failure point t_f (0 masks them; default 1)",
    )
    p.add_argument("--seed", type=int)
    p.add_argument("--curves", choices=("csv", "tensorboard", "wandb"), help="also log curves there")


def add_parser(commands: argparse._SubParsersAction) -> None:
    def command(name, help, description, run, train=False, run_is_input=False):
        p = commands.add_parser(name, help=help, description=description)
        p.add_argument("data", help="split rollout dataset (vla-shield collect, then dataset split)")
        if run_is_input:
            p.add_argument(
                "--run", dest="run_dir", required=True, help="run folder holding a trained risk head"
            )
        else:
            p.add_argument("--out", required=True, help="run folder")
        if train:
            _add_training_options(p)
        p.set_defaults(run=run)
        return p

    command(
        "probe",
        "per-layer, per-failure-type linear probe AUC and the injection layer",
        "Linear probes per captured site and failure type (Figure 2), the chosen injection site and "
        "why, and an LDA of its activations by failure type (Figure 3).",
        run_probe,
    )
    tr = command(
        "train-risk",
        "train the multi-objective risk head (BCE, TTF, NT-Xent)",
        "Train the risk head on the train split, early-stopped on val; evaluate on test.",
        run_train,
        train=True,
    )
    tr.add_argument("--losses", help="comma-separated subset of bce,ttf,ntxent")
    command(
        "select-risk",
        "train the head variants and keep the best on val (auc_time_matched)",
        "Train the risk-head variants (post-failure steps masked or not, step input or not) into "
        "OUT/<variant>/ and write OUT/selection.json with the one whose validation auc_time_matched is best.",
        run_select,
        train=True,
    )
    command(
        "ablate-risk",
        "the paper's Runs A-D (Table 3) on one split and seed",
        "Train Runs A (BCE), B (BCE+TTF), C (BCE+TTF+NT-Xent), D (NT-Xent) and C+step (C reading "
        "the episode step too) into OUT/run_<X>/ and write OUT/table3.json and table3.md.",
        run_ablate,
        train=True,
    )
    command(
        "calibrate",
        "calibration map chosen on val; ECE and Brier before/after (Figure 5)",
        "Choose the risk head's calibration map (temperature or isotonic, by cross-fitted ECE) on the "
        "validation steps it is trained on, fit it there and store it with the head.",
        run_calibrate,
        run_is_input=True,
    )
    command(
        "sweep-gate",
        "open-loop hysteresis-gate sweep: TPR/FPR/precision and lead time (Figure 6)",
        "Sweep delta_high, delta_low and K over calibrated risk traces; the operating point is chosen on "
        "val and reported on test (the test sweep is a figure only).",
        run_sweep,
        run_is_input=True,
    )
    command(
        "baselines",
        "trivial scores, SAFE-style MLP/LSTM and a linear probe, tuned like the head, with conformal bands",
        "The clock and (task, variant, step) scores, SAFE-style baselines on the deepest captured site and a "
        "linear probe, each tuned on val with the head's inputs, and the risk head, through the same split "
        "conformal bands (FPR <= alpha on successful rollouts); test predictions to predictions.parquet.",
        run_baselines,
        run_is_input=True,
    )
    iv = command(
        "intervals",
        "bootstrap intervals over test episodes for every model, margin and calibration figure",
        "Resample test episodes (stratified by outcome) and put 95% intervals on auc_time_matched, "
        "auc_prefailure, the head's margins over each baseline, ECE and Brier.",
        run_intervals,
        run_is_input=True,
    )
    iv.add_argument("--resamples", type=int, default=1000)
    command(
        "phase1",
        "probe, train-risk, calibrate, sweep-gate, baselines and intervals into one run folder",
        "All of Phase 1 and 1b in order, then RUN/summary.md.",
        run_phase1,
        train=True,
    )


def _dataset(path: str):
    from vlashield.rollout.dataset import RolloutDataset

    return RolloutDataset(path)


def _train_config(args: argparse.Namespace):
    from vlashield.config import load_config
    from vlashield.risk.training import RiskTrainConfig

    cfg = load_config(RiskTrainConfig, args.config) if args.config else RiskTrainConfig()
    changes = {
        "weights": args.weights and {**cfg.weights, **args.weights},
        "max_epochs": args.epochs,
        "seed": args.seed,
        "curves": args.curves,
        "post_failure_weight": args.post_failure_weight,
        "losses": getattr(args, "losses", None)
        and tuple(s.strip() for s in args.losses.split(",") if s.strip()),
    }
    cfg = dataclasses.replace(cfg, **{k: v for k, v in changes.items() if v is not None})
    head_changes = {"window": args.window, "time_input": args.step_input}
    head_changes = {k: v for k, v in head_changes.items() if v is not None}
    if head_changes:
        cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, **head_changes))
    cfg.validate()
    return cfg


def _report(metrics: dict, keys: tuple[str, ...], where: str) -> None:
    def fmt(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    out.print("  ".join(f"{k} {fmt(metrics.get(k))}" for k in keys))
    out.print(f"wrote {where}/metrics.json")


def run_probe(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_probe as probe

    console.print("fitting linear probes per site and failure type")
    m = probe(_dataset(args.data), args.out)
    out.print(f"injection site {m['injection_site']['site']}: {m['injection_site']['reason']}")
    _report(m["probe_best"], ("site", "wauc"), args.out)
    return 0


def run_train(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_train as train

    cfg = _train_config(args)
    m = with_progress(
        "risk head epochs", lambda progress: train(_dataset(args.data), args.out, cfg, progress)
    )
    _report(m, ("auc_time_matched", "auc_prefailure", "auc", "ttf_pearson_prefailure", "epochs"), args.out)
    return 0


def run_select(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_selection

    result = run_selection(_dataset(args.data), args.out, _train_config(args))
    for name, row in result["variants"].items():
        out.print(f"{name:28s} val auc_time_matched {row['val_auc_time_matched']:.3f}")
    out.print(f"chosen on val: {result['chosen']}; wrote {args.out}/selection.json")
    return 0


def run_ablate(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_ablation
    from vlashield.risk.summary import table3_markdown

    table = run_ablation(
        _dataset(args.data), args.out, _train_config(args), lambda name: console.print(f"Run {name}")
    )
    out.print(table3_markdown(table))
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_calibrate as calibrate

    m = calibrate(_dataset(args.data), args.run_dir)
    _report(m, ("temperature", "ece_before", "ece_after", "brier_before", "brier_after"), args.run_dir)
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_sweep as sweep

    m = sweep(_dataset(args.data), args.run_dir)
    chosen, best = m["gate_chosen_on_val"]["test"], m["gate_best_on_test_sweep"]["setting"]
    out.print(
        f"gate chosen on val, on test: {chosen}"
        if chosen
        else "no gate setting reaches episode FPR <= 0.1 on val"
    )
    out.print(f"(figure only: best on the test sweep itself: {best})")
    return 0


def run_baselines(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_baselines as baselines

    m = baselines(_dataset(args.data), args.run_dir)
    for name in ("clock", "context", "safe_mlp", "safe_lstm", "linear_probe", "risk_head_conformal"):
        if name in m:
            out.print(f"[bold]{name}")
            _report(m[name], ("auc_time_matched", "auc", "tpr", "fpr", "lead_steps"), args.run_dir)
    return 0


def run_intervals(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_intervals as intervals

    m = with_progress(
        "bootstrap resamples",
        lambda progress: intervals(_dataset(args.data), args.run_dir, args.resamples, progress=progress),
    )
    for key, stat in m["intervals"].items():
        if key.endswith("auc_time_matched") or key.startswith("ece"):
            out.print(f"{key:45s} {stat['value']:.3f} [{stat['ci95'][0]:.3f}, {stat['ci95'][1]:.3f}]")
    out.print(f"wrote {args.run_dir}/metrics.json")
    return 0


def run_phase1(args: argparse.Namespace) -> int:
    from vlashield.risk.phase1 import run_phase1 as phase1

    m = phase1(
        _dataset(args.data), args.out, _train_config(args), lambda name: console.print(f"[bold]{name}")
    )
    out.print((Path(args.out) / "summary.md").read_text())
    _report(m, ("auc_time_matched", "ece_after", "median_lead_steps"), args.out)
    return 0
