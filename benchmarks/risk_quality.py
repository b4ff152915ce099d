"""Phase 1 quality on the quick preset's held-out test episodes (issue 5's numbers).

    python benchmarks/risk_quality.py --data DATA_DIR [--out benchmarks/results/risk_quality.json] [--seeds 3]

DATA_DIR is a split ``quick`` collection (``vla-shield demo`` leaves one in runs/demo/dataset). Runs the
whole of Phase 1 (probes, risk head Run C, calibration, gate sweep, SAFE-style baselines) and the Runs A-D
ablation, on one split and seed, into a scratch folder, then prints and saves the figures against their
targets: wAUC >= 0.92, ECE after calibration <= 0.03, risk head AUC - best SAFE AUC >= 0.02, median
detection lead >= 15 steps at episode FPR <= 0.1. Then it retrains Run C (train, calibrate, sweep) at
the next ``--seeds`` - 1 seeds on the same split: the targets are judged at seed 0, the pipeline's, and
``seed_spread`` says how far they move with the seed alone (a 40-episode test split moves ECE and lead
time by more than the distance to their targets).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from vlashield.config import atomic_write_text, config_to_dict
from vlashield.risk.phase1 import (
    run_ablation,
    run_calibrate,
    run_phase1,
    run_sweep,
    run_train,
    table3_markdown,
)
from vlashield.risk.training import RiskTrainConfig
from vlashield.rollout.collect import PRESETS
from vlashield.rollout.dataset import RolloutDataset

TARGETS = {
    "wauc": (">=", 0.92),
    "ece_after": ("<=", 0.03),
    "auc_margin_over_safe": (">=", 0.02),
    "median_lead_steps": (">=", 15.0),
}


def seed_spread(dataset: RolloutDataset, run: Path, phase1: dict, seeds: int) -> dict:
    """Run C's target figures at seeds 0 .. seeds - 1 (seed 0 from ``phase1``; the SAFE AUC is seed 0's)."""
    rows = [phase1]
    for seed in range(1, seeds):
        print(f"Run C, seed {seed}", flush=True)
        folder = run / f"seed_{seed}"
        m = run_train(dataset, folder, RiskTrainConfig(seed=seed))
        run_calibrate(dataset, folder)
        rows.append(run_sweep(dataset, folder) | {"auc_margin_over_safe": m["auc"] - phase1["safe_auc"]})
    spread: dict = {"seeds": list(range(seeds))}
    for key in (*TARGETS, "auc"):
        spread[key] = [r.get(key) for r in rows]
    spread["val_chosen_gate_test_lead"] = [
        ((r.get("gate_chosen_on_val") or {}).get("test") or {}).get("median_lead_steps") for r in rows
    ]
    return spread


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="split rollout dataset (quick preset)")
    parser.add_argument("--out", default="benchmarks/results/risk_quality.json")
    parser.add_argument("--run", help="keep the run folders here (default: a temporary folder)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds Run C is trained at (default 3)")
    args = parser.parse_args()
    dataset = RolloutDataset(args.data)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run or tmp)
        started = time.time()
        m = run_phase1(dataset, run / "phase1", progress=lambda s: print(f"phase 1: {s}", flush=True))
        table = run_ablation(dataset, run / "ablation", progress=lambda s: print(f"Run {s}", flush=True))
        spread = seed_spread(dataset, run / "seeds", m, args.seeds)
        seconds = time.time() - started
    result = {
        # The collection by what it is, not where it lies: the preset its config matches, and the policy.
        "dataset_preset": next(
            (n for n, c in PRESETS.items() if config_to_dict(c) == dataset.manifest["config"]), "custom"
        ),
        "policy_fingerprint": dataset.manifest["policy_fingerprint"],
        "episodes": len(dataset.episodes),
        "seconds": round(seconds, 1),
        **{
            k: m.get(k)
            for k in (
                "wauc",
                "auc",
                "ap",
                "ttf_pearson",
                "silhouette",
                "temperature",
                "ece_before",
                "ece_after",
                "brier_before",
                "brier_after",
                "safe_auc",
                "auc_margin_over_safe",
                "median_lead_steps",
                "injection_site",
            )
        },
        "gate_at_fpr": m.get("gate_at_fpr"),
        "gate_chosen_on_val": m.get("gate_chosen_on_val"),
        "safe_mlp": m.get("safe_mlp"),
        "safe_lstm": m.get("safe_lstm"),
        "risk_head_conformal": m.get("risk_head_conformal"),
        "table3": table,
        "seed_spread": spread,
        "targets": {},
    }
    for key, (op, target) in TARGETS.items():
        value = result.get(key)
        met = value is not None and (value >= target if op == ">=" else value <= target)
        at_seeds = [v for v in spread[key] if v is not None]
        every = len(at_seeds) == len(spread[key]) and all(
            v >= target if op == ">=" else v <= target for v in at_seeds
        )
        result["targets"][key] = {
            "value": value,
            "target": f"{op} {target}",
            "met": bool(met),
            "at_seeds": spread[key],
            "met_at_every_seed": bool(every),
        }
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(table3_markdown(table))
    for key, t in result["targets"].items():
        seeds = ", ".join("n/a" if v is None else f"{v:.3f}" for v in t["at_seeds"])
        print(
            f"{key:>22}: {t['value']} (target {t['target']}): {'met' if t['met'] else 'NOT met'}; "
            f"seeds {seeds}: {'met at every seed' if t['met_at_every_seed'] else 'not met at every seed'}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
