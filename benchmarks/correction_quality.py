"""Phase 2 on the quick preset: fitting time, Table 4 and the potent / null split, recorded as JSON.

    python benchmarks/correction_quality.py --data QUICK_DIR --run PHASE1_RUN [--seeds 3]
        [--out benchmarks/results/correction_quality.json]

QUICK_DIR is a split ``quick`` collection and PHASE1_RUN a Phase 1 run folder on it (``vla-shield demo``
leaves both: ``runs/demo/dataset`` and ``runs/demo/phase1``). The run folder is copied, so the demo's
own artifacts stay as they were. For each flow seed: ``fit-subspace`` then ``train-flow`` (all three
roles), timed together in this process (one torch thread); then one ``potent`` split (one held-out
episode per task). Targets: fitting subspace + conceptors + flow within 5 minutes; the
conceptor residual's norm at least 10x both controls' (reported as the ratio per seed, per-sample and
noise-free). The oracle-trigger rescue test is not run here: the quick preset's test split holds one or
two failed action- or joint-noise episodes, too few for a rate; run ``vla-shield rescue-test`` on a larger
collection (docs/results.md, docs/correction.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch

from vlashield.correction.phase2 import run_fit_subspace, run_potent, run_train_flow
from vlashield.correction.training import FlowConfig
from vlashield.io import code_version, write_json
from vlashield.rollout.dataset import RolloutDataset


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--run", required=True, help="Phase 1 run folder on DATA (copied, not changed)")
    parser.add_argument("--seeds", type=int, default=3, help="flow training seeds")
    parser.add_argument("--out", default="benchmarks/results/correction_quality.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    torch.set_num_threads(1)
    from vlashield.policies.factory import load_policy

    dataset = RolloutDataset(args.data)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        shutil.copytree(args.run, run)
        for seed in range(args.seeds):
            started = time.time()
            subspace = run_fit_subspace(dataset, run)["subspace"]
            flows = run_train_flow(dataset, run, FlowConfig(seed=seed))["flows"]
            seconds = time.time() - started
            method = flows["conceptor"]
            ratios = {
                f"{key}_vs_{control}": method[key] / flows[control][key]
                for control in ("gaussian", "own_encoder")
                for key in ("residual_norm", "mean_residual_norm")
            }
            rows.append(
                {"seed": seed, "fit_seconds": round(seconds, 1), "flows": flows, "norm_ratios": ratios}
            )
            print(f"seed {seed}: fitted in {seconds:.0f} s; norm ratios {ratios}", flush=True)
        potent = run_potent(dataset, run, load_policy(), per_task=1)["potent"]
    result = {
        **dataset.provenance(),
        "episodes": {k: len(v) for k, v in dataset.splits().items()},
        "subspace": subspace,
        "seeds": rows,
        "potent": {k: v for k, v in potent.items() if k != "eigenvalues"},
        "targets": {
            "fit_within_300_s": all(r["fit_seconds"] <= 300 for r in rows),
            "norm_ratio_at_least_10_every_seed": all(
                r["norm_ratios"][f"residual_norm_vs_{c}"] >= 10
                for r in rows
                for c in ("gaussian", "own_encoder")
            ),
            "rescue": "not measured here: vla-shield rescue-test on a larger collection (docstring)",
        },
    }
    result["code"] = code
    write_json(args.out, result)
    print(json.dumps(result["targets"], indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
