"""Phase 1 quality on the ``eval`` preset's held-out test episodes, at 3 training seeds, with intervals.

    python benchmarks/risk_quality.py --data EVAL_DIR [--seeds 3] [--workers 2] [--run DIR] [--no-ablation]
        [--fresh-test FRESH_DIR] [--variant NAME]

EVAL_DIR is an ``eval`` collection (``vla-shield collect --preset eval --out EVAL_DIR``); it is split
by layout 45 / 20 / 35 % (seed 0) unless it already has splits. Stages, every choice on validation:

1. **Head variant** at seed 0 (``run_selection``): post-failure steps in the loss or masked out, the
   episode step as an input or not; the variant with the best validation ``auc_time_matched`` is kept.
2. **Phase 1 at every seed** with that variant: probes, head, calibration map, gate (chosen on val),
   baselines (clock, (task, variant, step), SAFE MLP / LSTM and a linear probe, each tuned on val over
   its grid with the head's inputs, and retrained at the seed), bootstrap intervals over test episodes.
3. **Runs A-D** (Table 3) at seed 0 with the chosen variant's inputs and loss weights (Run C is seed 0's
   head of stage 2, and the Table 3 run that flips C's step input is the stage-1 variant that differs
   from the chosen one by the step input alone).

Targets (the issue's): auc_time_matched >= 0.92 and >= 0.10 above the (task, variant, step) baseline;
margin over the best like-for-like learned baseline >= 0.02 with its interval above 0; ECE after
calibration <= 0.03 on all and on pre-failure steps; the val-chosen gate's test episode FPR <= 0.1 and
median lead >= 15 steps before t_f. A target is **met** when it holds at every seed *with its interval*
(the 95% lower bound above a ``>=`` target, the upper bound below a ``<=`` one); ``point_met_at_every_seed``
says whether the point estimates alone hold. Jobs run in ``--workers`` processes (one torch thread each).

``--fresh-test FRESH_DIR`` re-measures on episodes nobody has looked at: EVAL_DIR's train and val splits
stay, and the test split becomes every episode of FRESH_DIR (another collection of the same policy and
sites, with seeds of its own; :func:`~vlashield.rollout.dataset.with_fresh_test`). ``--variant NAME``
skips stage 1 and uses a head variant that stage 1 chose before on the same train and val splits (it
implies ``--no-ablation``, whose flipped-step run comes from stage 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from vlashield.config import config_from_dict, config_to_dict
from vlashield.io import code_version, write_json
from vlashield.risk.baselines import BASELINES
from vlashield.risk.phase1 import ABLATION_RUNS, HEAD_VARIANTS, with_variant
from vlashield.risk.summary import table3_markdown
from vlashield.risk.training import RiskTrainConfig
from vlashield.rollout.dataset import RolloutDataset, with_fresh_test

FRACTIONS = (0.45, 0.2, 0.35)


def _job(kind: str, data: str, folder: str, cfg: dict) -> dict:
    """One stage job in a worker process: ``train`` (a head) or ``phase1`` (everything)."""
    import torch

    from vlashield.risk.phase1 import run_phase1, run_train

    torch.set_num_threads(1)
    dataset = RolloutDataset(data)
    train_cfg = config_from_dict(RiskTrainConfig, cfg)
    if kind == "train":
        return run_train(dataset, folder, train_cfg)
    return run_phase1(dataset, folder, train_cfg)


def _run_all(pool: ProcessPoolExecutor, jobs: dict[str, tuple], label: str) -> dict[str, dict]:
    futures = {name: pool.submit(_job, *job) for name, job in jobs.items()}
    out = {}
    for name, future in futures.items():
        out[name] = future.result()
        print(f"{label}: {name} done", flush=True)
    return out


def _ci(m: dict, key: str) -> dict:
    return m["intervals"][key]


def seed_row(m: dict) -> dict[str, Any]:
    """One seed's target figures, each {value, ci95} (the gate's as rates with Wilson intervals)."""
    best = m["best_learned_baseline"]
    gate = (m.get("gate_chosen_on_val") or {}).get("test") or {}
    return {
        "auc_time_matched": _ci(m, "risk_head.auc_time_matched"),
        "auc_prefailure": _ci(m, "risk_head.auc_prefailure"),
        "margin_over_context": _ci(m, "margin_over_context.auc_time_matched"),
        "best_learned_baseline": best,
        "margin_over_best_learned": _ci(m, f"margin_over_{best}.auc_time_matched"),
        "ece_after_all": _ci(m, "ece_after.all"),
        "ece_after_prefailure": _ci(m, "ece_after.prefailure"),
        "gate_episode_fpr": {"value": gate.get("episode_fpr"), "ci95": gate.get("episode_fpr_ci95")},
        "gate_episode_tpr": {"value": gate.get("episode_tpr"), "ci95": gate.get("episode_tpr_ci95")},
        "gate_median_lead_steps": {"value": gate.get("median_lead_steps"), "ci95": None},
        "gate_setting": {k: gate.get(k) for k in ("delta_high", "delta_low", "exit_steps")},
        "baselines": {b: _ci(m, f"{b}.auc_time_matched") for b in BASELINES},
        "margins": {b: _ci(m, f"margin_over_{b}.auc_time_matched") for b in BASELINES},
        "wauc_types_mean": m.get("wauc_types_mean"),
        "by_type": m.get("by_type"),
        "ttf_pearson_prefailure": m.get("ttf_pearson_prefailure"),
        "auc_all_steps": m.get("auc"),
        "clock_auc_all_steps": m.get("clock", {}).get("auc"),
        "calibration": m.get("calibration"),
        "temperature": m.get("temperature"),
        "injection_site": m.get("injection_site", {}).get("site"),
        "probe_best": m.get("probe_best"),
        "baseline_tuning": m.get("baseline_tuning"),
        "conformal": {
            k: {x: m.get(k, {}).get(x) for x in ("tpr", "fpr", "fpr_ci95", "lead_steps", "guarantee_holds")}
            for k in ("risk_head_conformal", "safe_mlp", "safe_lstm")
        },
    }


TARGETS = {
    "auc_time_matched": (">=", 0.92),
    "margin_over_context": (">=", 0.10),
    "margin_over_best_learned": (">=", 0.02),
    "ece_after_all": ("<=", 0.03),
    "ece_after_prefailure": ("<=", 0.03),
    "gate_episode_fpr": ("<=", 0.10),
    "gate_median_lead_steps": (">=", 15.0),
}


def judge(rows: list[dict]) -> dict[str, dict]:
    out = {}
    for key, (op, target) in TARGETS.items():
        values = [r[key]["value"] for r in rows]
        bounds = [(r[key]["ci95"] or [None, None])[0 if op == ">=" else 1] for r in rows]

        def ok(v, op=op, target=target):
            return v is not None and (v >= target if op == ">=" else v <= target)

        out[key] = {
            "target": f"{op} {target}",
            "values": values,
            "interval_bounds": bounds,
            "point_met_at_every_seed": all(ok(v) for v in values),
            "met": all(ok(v) for v in values) and all(b is None or ok(b) for b in bounds),
        }
    # the margin's interval must also exclude 0 at every seed
    out["margin_over_best_learned"]["interval_above_zero_at_every_seed"] = all(
        r["margin_over_best_learned"]["ci95"][0] > 0 for r in rows
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="the eval collection")
    parser.add_argument("--out", default="benchmarks/results/risk_quality.json")
    parser.add_argument("--run", help="keep the run folders here (default: a temporary folder)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-ablation", action="store_true", help="skip Runs A-D")
    parser.add_argument("--fresh-test", help="test on every episode of this collection instead")
    parser.add_argument(
        "--variant", choices=sorted(HEAD_VARIANTS), help="skip stage 1: use this head variant"
    )
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    args.no_ablation = args.no_ablation or args.variant is not None
    dataset = RolloutDataset(args.data)
    if dataset.splits() is None:
        dataset.split(FRACTIONS, seed=0)
    tmp = tempfile.TemporaryDirectory()
    run = Path(args.run or tmp.name)
    if args.fresh_test:
        dataset = with_fresh_test(dataset, RolloutDataset(args.fresh_test), run / "data")
        args.data = str(dataset.path)
    test = set(dataset.splits()["test"])
    test_rows = [e for e in dataset.episodes if e["id"] in test]
    print(
        f"test split: {len(test_rows)} episodes, {sum(not e['success'] for e in test_rows)} failures",
        flush=True,
    )
    started = time.time()
    base = RiskTrainConfig()
    context = multiprocessing.get_context("spawn")
    with tmp, ProcessPoolExecutor(args.workers, mp_context=context) as pool:
        if args.variant:
            table, chosen = None, args.variant
        else:
            jobs = {
                name: (
                    "train",
                    args.data,
                    str(run / "selection" / name),
                    config_to_dict(with_variant(base, spec)),
                )
                for name, spec in HEAD_VARIANTS.items()
            }
            selection = _run_all(pool, jobs, "selection")
            table = {
                n: {"spec": HEAD_VARIANTS[n], "val_auc_time_matched": m["val_auc_time_matched"]}
                for n, m in selection.items()
            }
            chosen = max(table, key=lambda n: table[n]["val_auc_time_matched"])
        cfg = with_variant(base, HEAD_VARIANTS[chosen])
        print(f"chosen on val: {chosen}", flush=True)
        jobs = {
            f"seed_{s}": (
                "phase1",
                args.data,
                str(run / f"seed_{s}"),
                config_to_dict(dataclasses.replace(cfg, seed=s)),
            )
            for s in range(args.seeds)
        }
        if not args.no_ablation:
            jobs |= {
                f"run_{name}": (
                    "train",
                    args.data,
                    str(run / "ablation" / name),
                    config_to_dict(with_variant(cfg, spec)),
                )
                for name, spec in ABLATION_RUNS.items()
                if name in ("A", "B", "D")  # C and the flipped-step run are trained already (module doc)
            }
        results = _run_all(pool, jobs, "phase 1")
    table3 = {}
    if not args.no_ablation:
        extra = next(n for n in ABLATION_RUNS if n not in ("A", "B", "C", "D"))
        flipped = next(
            n
            for n, spec in HEAD_VARIANTS.items()
            if spec["time_input"] != cfg.head.time_input
            and spec["post_failure_weight"] == cfg.post_failure_weight
        )
        results["run_C"], results[f"run_{extra}"] = results["seed_0"], selection[flipped]
        keys = ("losses", "time_input", "auc_time_matched", "auc_prefailure", "wauc", "ap", "ttf_pearson")
        for name in ABLATION_RUNS:
            m = results[f"run_{name}"]
            table3[name] = {k: m[k] for k in (*keys, "ttf_pearson_prefailure", "silhouette", "auc")}
    rows = [seed_row(results[f"seed_{s}"]) for s in range(args.seeds)]
    result = {
        **dataset.provenance(),
        "policy_fingerprint": dataset.manifest["policy_fingerprint"],
        "episodes": len(dataset.episodes),
        "split": {k: len(v) for k, v in dataset.splits().items()},
        "test_failures": sum(not e["success"] for e in test_rows),
        "seconds": round(time.time() - started, 1),
        "selection": {
            "variants": table,
            "chosen": chosen,
            "chosen_on": "given (--variant)" if args.variant else "val auc_time_matched at seed 0",
        },
        "seeds": rows,
        "targets": judge(rows),
        "table3": table3,
    }
    result["code"] = code
    write_json(args.out, result)
    if table3:
        print(table3_markdown(table3))
    for key, t in result["targets"].items():
        vals = ", ".join("n/a" if v is None else f"{v:.3f}" for v in t["values"])
        print(f"{key:>26}: {vals} (target {t['target']}): {'met' if t['met'] else 'NOT met'}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
