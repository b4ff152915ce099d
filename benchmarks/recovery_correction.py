"""Corrections learned from recoveries, end to end: recovery data, training through the frozen policy,
and the oracle-trigger rescue test on held-out points, against the action-space head, a random direction
of the residual's norm and the expert.

    python benchmarks/recovery_correction.py --data DATA --out DIR [--budget 20]
        [--families action_noise,joint_noise] [--sites expert.layer.4] [--safe-weights 0.3,1,3]
        [--max-norms auto] [--train-only]

DATA: a collection with failed episodes of ``--families`` (benchmarks/recovery_collect.json: action and
joint noise; benchmarks/recovery_collect_state_bias.json: the state bias; seeds ``seeds.COLLECT_RECOVERY``),
split here 50 / 15 / 35 % by layout if it is not split yet.

1. Recovery data (``vlashield.correction.recovery``): train and val points (every 4th step of
   [t_f - 2H, t_f] of failed episodes of ``--families``, two random points of successful ones) ->
   ``DIR/points``; test points (t_f - 2H, t_f - H and t_f of failed episodes, one random point of
   successful ones) -> ``DIR/test_points``.
2. Training (``vlashield.correction.behaviour``): the residual and the action head for every candidate
   site, safe weight and bound on |delta| (``auto``: the 95th percentile of the site's spread, or a
   number), early-stopped on val; per kind the candidate with the lowest val executed-chunk error to the
   expert at failing points plus change at safe points is chosen (val only). ``--train-only`` stops
   here (the candidates' figures, no rescue test).
3. The rescue test (``vlashield.correction.recovery_rescue``) of the chosen residual and action head and
   the random control on the test points; the expert's success from the same points is the ceiling.

``benchmarks/results/recovery_correction.json`` (``--result``: the data counts, every candidate's
figures, the choice, the rescue summary with McNemar p) and beside it ``<result>_rows.json`` (every test
point's outcomes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from vlashield.config import config_to_dict
from vlashield.correction.behaviour import KINDS, BehaviourConfig, RecoveryCorrection, train_correction
from vlashield.correction.phase2 import rescue_table
from vlashield.correction.recovery import RecoveryConfig, RecoveryData, collect_recovery
from vlashield.correction.recovery_rescue import recovery_rescue
from vlashield.io import read_json, write_json
from vlashield.policies.factory import load_policy
from vlashield.rollout.dataset import RolloutDataset


def printer(what: str, every: int = 10):
    started = time.time()
    return lambda done, total: (
        (done % every == 0 or done == total)
        and print(f"{what}: {done}/{total} ({time.time() - started:.0f} s)", flush=True)
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--budget", type=int, default=20, help="steps a correction stays on from a point")
    parser.add_argument("--families", default="action_noise,joint_noise", help="of the failed episodes")
    parser.add_argument("--sites", default="expert.layer.4")
    parser.add_argument("--safe-weights", default="0.3,1,3")
    parser.add_argument("--max-norms", default="auto", help="bounds on |delta| to try: auto or numbers")
    parser.add_argument("--train-only", action="store_true", help="train and choose; no rescue test")
    parser.add_argument("--result", default="benchmarks/results/recovery_correction.json")
    args = parser.parse_args()
    started, out = time.time(), Path(args.out)
    torch.set_num_threads(1)
    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    if dataset.splits() is None:
        dataset.split((0.5, 0.15, 0.35))
    horizon = int(dataset.manifest["config"]["labels"]["horizon"])
    families = tuple(args.families.split(","))
    train_cfg = RecoveryConfig(families=families)
    test_cfg = RecoveryConfig(every=horizon, safe_points=1, families=families, splits=("test",))
    data_summary = collect_recovery(dataset, policy, out / "points", train_cfg, printer("train/val points"))
    test_summary = collect_recovery(dataset, policy, out / "test_points", test_cfg, printer("test points"))
    data = RecoveryData(out / "points")

    candidates, chosen = [], {}
    bounds = [None if b == "auto" else float(b) for b in args.max_norms.split(",")]
    grid = [
        (kind, site, weight, bound)
        for kind in KINDS
        for site in args.sites.split(",")
        for weight in map(float, args.safe_weights.split(","))
        for bound in (bounds if kind == "residual" else [None])  # the action head has no delta to bound
    ]
    for kind, site, weight, bound in grid:
        cfg = BehaviourConfig(kind=kind, site=site, safe_weight=weight, max_norm=bound)
        model, figures = train_correction(data, policy, cfg)
        score = figures["val_failing_error"] + figures["val_safe_change"]
        candidates.append({"config": config_to_dict(cfg), "score": score, **figures})
        error, before = figures["val_failing_error"], figures["val_failing_error_uncorrected"]
        print(f"{kind} {site} safe_weight {weight} max_norm {figures['max_norm']:.3g}: val error "
              f"{error:.3f} (uncorrected {before:.3f}), safe change {figures['val_safe_change']:.4f}, "
              f"{figures['seconds']} s", flush=True)  # fmt: skip
        if kind not in chosen or score < chosen[kind][0]:
            chosen[kind] = (score, model)
    for _, model in chosen.values():
        model.save_pretrained(out / "corrections")
    result = {
        "what": "corrections trained on the expert's recoveries through the frozen policy; oracle-trigger "
        "rescue on held-out test points; command: python benchmarks/recovery_correction.py "
        + " ".join(a if "/" not in a else Path(a).name for a in sys.argv[1:]),
        "data": {"collection": dataset.manifest["config"], "points": data_summary,
                 "test_points": test_summary,
                 "split_fractions": read_json(dataset.path / "splits.json")["fractions"]},
        "candidates": candidates,
        "chosen": {k: config_to_dict(m.config) for k, (_, m) in chosen.items()},
        "budget": args.budget,
    }  # fmt: skip
    if args.train_only:
        write_json(Path(args.result), result | {"wall_s": round(time.time() - started, 1)})
        return
    corrections = {k: RecoveryCorrection.from_pretrained(out / "corrections", k, policy) for k in chosen}
    rows_path = Path(args.result).with_name(Path(args.result).stem + "_rows.json")
    summary = recovery_rescue(RecoveryData(out / "test_points"), dataset, policy, corrections, rows_path,
                              budget=args.budget, progress=printer("test points", 5))  # fmt: skip
    print(rescue_table(summary))
    write_json(Path(args.result), result | {"rescue": summary, "wall_s": round(time.time() - started, 1)})


if __name__ == "__main__":
    main()
