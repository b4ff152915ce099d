"""Phase 1 quality on the quick preset's held-out test episodes (issue 5's numbers).

    python benchmarks/risk_quality.py --data DATA_DIR [--out benchmarks/results/risk_quality.json]

DATA_DIR is a split ``quick`` collection (``vla-shield demo`` leaves one in runs/demo/dataset). Runs the
whole of Phase 1 (probes, risk head Run C, calibration, gate sweep, SAFE-style baselines) and the Runs A-D
ablation, on one split and seed, into a scratch folder, then prints and saves the figures against their
targets: wAUC >= 0.92, ECE after calibration <= 0.03, risk head AUC - best SAFE AUC >= 0.02, median
detection lead >= 15 steps at episode FPR <= 0.1.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from vlashield.config import atomic_write_text, config_to_dict
from vlashield.risk.phase1 import run_ablation, run_phase1, table3_markdown
from vlashield.rollout.collect import PRESETS
from vlashield.rollout.dataset import RolloutDataset

TARGETS = {
    "wauc": (">=", 0.92),
    "ece_after": ("<=", 0.03),
    "auc_margin_over_safe": (">=", 0.02),
    "median_lead_steps": (">=", 15.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="split rollout dataset (quick preset)")
    parser.add_argument("--out", default="benchmarks/results/risk_quality.json")
    parser.add_argument("--run", help="keep the run folders here (default: a temporary folder)")
    args = parser.parse_args()
    dataset = RolloutDataset(args.data)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run or tmp)
        started = time.time()
        m = run_phase1(dataset, run / "phase1", progress=lambda s: print(f"phase 1: {s}", flush=True))
        table = run_ablation(dataset, run / "ablation", progress=lambda s: print(f"Run {s}", flush=True))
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
        "safe_mlp": m.get("safe_mlp"),
        "safe_lstm": m.get("safe_lstm"),
        "risk_head_conformal": m.get("risk_head_conformal"),
        "table3": table,
        "targets": {},
    }
    for key, (op, target) in TARGETS.items():
        value = result.get(key)
        met = value is not None and (value >= target if op == ">=" else value <= target)
        result["targets"][key] = {"value": value, "target": f"{op} {target}", "met": bool(met)}
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(table3_markdown(table))
    for key, t in result["targets"].items():
        print(f"{key:>22}: {t['value']} (target {t['target']}): {'met' if t['met'] else 'NOT met'}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
