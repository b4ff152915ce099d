"""Corrections learned from recoveries, end to end: recovery data, training through the frozen policy,
DAgger rounds, and the oracle-trigger rescue test on held-out points, against the action-space head, a
random direction of the residual's norm and the expert.

    python benchmarks/recovery_correction.py --data DATA --out DIR [--test-data TEST] [--budget 20]
        [--families action_noise,joint_noise] [--sites expert.layer.4] [--head-sites SITES]
        [--safe-weights 0.3,1,3]
        [--max-norms auto] [--potent off|on|both] [--dagger-rounds 0] [--train-only]

DATA: a collection with failed episodes of ``--families`` (benchmarks/recovery_collect.json: action and
joint noise; benchmarks/recovery_collect_state_bias.json: the state bias; seeds ``seeds.COLLECT_RECOVERY``),
split here 50 / 15 / 35 % by layout if it is not split yet. TEST: another collection whose episodes are
all test points (benchmarks/recovery_collect_test.json), in place of DATA's test split.

1. Recovery data (``vlashield.recovery.data``): train and val points (every 4th step of
   [t_f - 2H, t_f] of failed episodes of ``--families``, two random points of successful ones) ->
   ``DIR/points``; test points (t_f - 2H, t_f - H and t_f of failed episodes, one random point of
   successful ones, of at most ``--safe-episodes`` of them) -> ``DIR/test_points``.
2. Training (``vlashield.recovery.corrections``): the residual for every candidate site, U_k (full or
   potent-restricted), safe weight and bound on |delta| (``auto``: the 95th percentile of the site's
   spread, or a number), and the action head per site and safe weight, early-stopped on val; per kind the
   candidate with the lowest val executed-chunk error to the expert at failing points plus change at
   safe points is chosen (val only). Beside them, how much of the expert's change of the executed
   actions at the val failing points a delta at the chosen site can reach to first order, through the
   whole site and through U_k (``potent.reachable_share``). ``--train-only`` stops here.
3. DAgger (``vlashield.recovery.dagger``): per round, the current residual's branches from the
   recoverable train and val failing points, their states relabelled by the expert -> ``DIR/dagger<r>``;
   the chosen residual's config retrained on the points and every round so far (the round's val figures
   and its branches' success from the training points are kept); the action head is retrained on the
   same union after the last round.
4. The rescue test (``vlashield.recovery.rescue``) of the residual of every round, the action
   head and the random control on the test points; the expert's success from the same points is the
   ceiling.

``benchmarks/results/recovery_correction.json`` (``--result``: the data counts, every candidate's
figures, the choice, the reach, the rounds, the rescue summary with McNemar p) and beside it
``<result>_rows.json`` (every test point's outcomes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vlashield.config import config_to_dict
from vlashield.correction.phase2 import rescue_table
from vlashield.correction.potent import reachable_share
from vlashield.io import code_version, read_json, wall_times, write_json
from vlashield.policies.factory import load_policy
from vlashield.recovery.corrections import (
    KINDS,
    BehaviourConfig,
    RecoveryCorrection,
    site_jacobians,
    train_correction,
)
from vlashield.recovery.dagger import collect_dagger
from vlashield.recovery.data import RecoveryConfig, RecoveryData, collect_recovery
from vlashield.recovery.rescue import recovery_rescue
from vlashield.rollout.dataset import RolloutDataset


def printer(what: str, every: int = 10):
    started = time.time()
    return lambda done, total: (
        (done % every == 0 or done == total)
        and print(f"{what}: {done}/{total} ({time.time() - started:.0f} s)", flush=True)
    )


def train_grid(data, policy, args) -> tuple[list[dict], dict[str, tuple[float, RecoveryCorrection]]]:
    """Step 2's candidates and the val choice per kind."""
    bounds = [None if b == "auto" else float(b) for b in args.max_norms.split(",")]
    potents = {"off": [False], "on": [True], "both": [False, True]}[args.potent]
    grid = [
        BehaviourConfig(kind=kind, site=site, safe_weight=weight, max_norm=bound, potent=potent)
        for kind in KINDS
        for site in (args.sites if kind == "residual" else args.head_sites or args.sites).split(",")
        for weight in map(float, args.safe_weights.split(","))
        # the action head has no delta to bound or restrict
        for bound in (bounds if kind == "residual" else [None])
        for potent in (potents if kind == "residual" else [False])
    ]
    candidates, chosen = [], {}
    for cfg in grid:
        model, figures = train_correction(data, policy, cfg)
        candidates.append({"config": config_to_dict(cfg), "score": score(figures), **figures})
        report(cfg, figures)
        if cfg.kind not in chosen or score(figures) < chosen[cfg.kind][0]:
            chosen[cfg.kind] = (score(figures), model)
    return candidates, chosen


def score(figures: dict) -> float:
    return figures["val_failing_error"] + figures["val_safe_change"]


def report(cfg: BehaviourConfig, figures: dict, what: str = "") -> None:
    print(f"{what}{cfg.kind} {cfg.site} potent {cfg.potent} safe_weight {cfg.safe_weight} max_norm "
          f"{figures['max_norm']:.3g}: val error {figures['val_failing_error']:.3f} (uncorrected "
          f"{figures['val_failing_error_uncorrected']:.3f}), safe change {figures['val_safe_change']:.4f}, "
          f"{figures['seconds']} s", flush=True)  # fmt: skip


def reach(data: RecoveryData, policy, model: RecoveryCorrection) -> dict[str, float]:
    """Shares of the expert's change at val recoverable failing points a delta can reach (module doc)."""
    rows = np.asarray([i for i in data.select("val", "failing") if data.rows[i]["expert_success"]])
    n = policy.n_action_steps * policy.chunk_shape[1]
    jacobians = [j[:n] for j in site_jacobians(data, policy, model.site, rows)]
    changes = (data.arrays["expert_chunk"][rows] - data.arrays["own_chunk"][rows]).reshape(len(rows), -1)
    return {
        "points": len(rows),
        "site": reachable_share(jacobians, changes[:, :n]),
        "U_k": reachable_share(jacobians, changes[:, :n], model.subspace.basis_),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--test-data", help="a collection of test episodes (default: DATA's test split)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--budget", type=int, default=20, help="steps a correction stays on from a point")
    parser.add_argument("--families", default="action_noise,joint_noise", help="of the failed episodes")
    parser.add_argument("--sites", default="expert.layer.4")
    parser.add_argument("--head-sites", help="the action head's candidate sites (default: --sites)")
    parser.add_argument("--safe-weights", default="0.3,1,3")
    parser.add_argument("--max-norms", default="auto", help="bounds on |delta| to try: auto or numbers")
    parser.add_argument("--potent", choices=("off", "on", "both"), default="off", help="U_k potent-only")
    parser.add_argument("--dagger-rounds", type=int, default=0)
    parser.add_argument("--safe-episodes", type=int, help="successful test episodes drawn for safe points")
    parser.add_argument("--train-only", action="store_true", help="train and choose; no rounds, no test")
    parser.add_argument("--result", default="benchmarks/results/recovery_correction.json")
    args = parser.parse_args()
    started, out = time.time(), Path(args.out)
    fresh = not out.exists()  # no points, rounds or rescue rows to resume from
    torch.set_num_threads(1)
    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    if dataset.splits() is None:
        dataset.split((0.5, 0.15, 0.35))
    test_dataset = dataset if args.test_data is None else RolloutDataset(args.test_data)
    if test_dataset.splits() is None:
        test_dataset.split((0.0, 0.0, 1.0))
    horizon = int(dataset.manifest["config"]["labels"]["horizon"])
    families = tuple(args.families.split(","))
    train_cfg = RecoveryConfig(families=families)
    test_cfg = RecoveryConfig(every=horizon, safe_points=1, families=families, splits=("test",),
                              safe_episodes=args.safe_episodes)  # fmt: skip
    data_summary = collect_recovery(dataset, policy, out / "points", train_cfg, printer("train/val points"))
    test_summary = collect_recovery(
        test_dataset, policy, out / "test_points", test_cfg, printer("test points")
    )
    data = RecoveryData(out / "points")

    candidates, chosen = train_grid(data, policy, args)
    for _, model in chosen.values():
        model.save_pretrained(out / "corrections")
    result = {
        "what": "corrections trained on the expert's recoveries through the frozen policy; oracle-trigger "
        "rescue on held-out test points; command: python benchmarks/recovery_correction.py "
        + " ".join(a if "/" not in a else Path(a).name for a in sys.argv[1:]),
        "data": {"collection": dataset.manifest["config"], "points": data_summary,
                 "test_collection": test_dataset.manifest["config"], "test_points": test_summary,
                 "split_fractions": read_json(dataset.path / "splits.json")["fractions"]},
        "candidates": candidates,
        "chosen": {k: config_to_dict(m.config) for k, (_, m) in chosen.items()},
        "reach": reach(data, policy, chosen["residual"][1]),
        "budget": args.budget,
    }  # fmt: skip
    print(f"reach of the expert's change at val failing points: {result['reach']}", flush=True)
    if args.train_only:
        timing = wall_times(args.result, time.time() - started, fresh) | {"code": code_version()}
        write_json(Path(args.result), result | timing)
        return
    corrections = {"residual": chosen["residual"][1], "action_head": chosen["action_head"][1]}
    rounds, parts = [], [data]
    for r in range(1, args.dagger_rounds + 1):
        previous = corrections["residual"]
        summary = collect_dagger(data, dataset, policy, previous, out / f"dagger{r}", r, args.budget,
                                 printer(f"round {r} branches", 5))  # fmt: skip
        parts.append(RecoveryData(out / f"dagger{r}"))
        joined = RecoveryData.union(parts)
        model, figures = train_correction(joined, policy, previous.config)
        report(model.config, figures, f"round {r}: ")
        model.save_pretrained(out / f"corrections_round{r}")
        corrections[f"residual_round{r - 1}"] = previous
        corrections["residual"] = model
        rounds.append(summary | {"val": {k: v for k, v in figures.items() if k != "history"}})
    if rounds:
        head_cfg = chosen["action_head"][1].config
        corrections["action_head"], figures = train_correction(joined, policy, head_cfg)
        report(head_cfg, figures, "action head on the rounds' union: ")
    result["rounds"] = rounds
    rows_path = Path(args.result).with_name(Path(args.result).stem + "_rows.json")
    summary = recovery_rescue(RecoveryData(out / "test_points"), test_dataset, policy, corrections, rows_path,
                              budget=args.budget, progress=printer("test points", 5))  # fmt: skip
    print(rescue_table(summary))
    timing = wall_times(args.result, time.time() - started, fresh) | {"code": code_version()}
    write_json(Path(args.result), result | {"rescue": summary} | timing)


if __name__ == "__main__":
    main()
