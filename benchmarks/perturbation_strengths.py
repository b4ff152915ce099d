"""Tune perturbation strengths: the learned policy's and the scripted expert's success at a grid of strengths.

    python benchmarks/perturbation_strengths.py [--episodes 6] [--variants joint_noise/continuous,...]
        [--defaults-only]

The band: the learned policy's success between 0.3 and 0.8 per variant, averaged over tasks, so that there
are failures to predict and successes to protect; and the scripted expert, which reads the true state,
still at >= 0.8 on every task, so that the failures are ones a controller could have avoided (a
perturbation that defeats every controller tells nothing about a shield). The chosen defaults live in
``vlashield.envs.perturbations.VARIANTS``; this script records the evidence behind them. Variants not
asked for keep their earlier rows (same file, seeds and policy).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlashield import seeds
from vlashield.envs.perturbations import VARIANTS
from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
from vlashield.io import write_json
from vlashield.policies.factory import load_policy
from vlashield.rollout.check import expert_success

GRID = {
    "action_noise/continuous": (0.2, 0.3, 0.4, 0.6),
    "joint_noise/continuous": (0.002, 0.003, 0.005, 0.01),
    "joint_noise/intermittent": (0.03, 0.05, 0.1),
    "image_blur/continuous": (2.0, 4.0, 8.0, 12.0, 16.0),
    "camera_shift/continuous": (5.0, 10.0, 15.0, 20.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=6, help="policy episodes per task and strength")
    parser.add_argument(
        "--expert-episodes", type=int, default=10, help="expert episodes per task and strength"
    )
    parser.add_argument("--seed", type=int, default=seeds.STRENGTHS.first)
    parser.add_argument("--variants", default=",".join(GRID))
    parser.add_argument("--defaults-only", action="store_true", help="measure only the shipped defaults")
    parser.add_argument("--out", default="benchmarks/results/perturbation_strengths.json")
    args = parser.parse_args()
    previous = Path(args.out)
    fingerprint = load_policy(args.policy).fingerprint()
    earlier = json.loads(previous.read_text()) if previous.exists() else {}
    same = earlier.get("policy_fingerprint") == fingerprint and "variants" in earlier
    table: dict[str, dict[str, dict]] = earlier["variants"] if same else {}
    for variant in args.variants.split(","):
        table[variant] = {} if not args.defaults_only else table.get(variant, {})
        grid = () if args.defaults_only else GRID[variant]
        for strength in (*grid, None):  # None: the shipped defaults, per task where they differ
            cfg = PolicyEvalConfig(
                policy=args.policy,
                families=(variant,),
                episodes=args.episodes,
                seed=args.seed,
                strengths={} if strength is None else {variant: strength},
            )
            report = evaluate_policy(cfg)[variant]
            mean = report.pop("mean")
            expert = expert_success(variant, args.expert_episodes, args.seed, strength=strength)
            expert_min = min(r["success_rate"] for r in expert.values())
            key = "default" if strength is None else str(strength)
            table[variant][key] = {
                "mean": mean,
                "per_task": report,
                "expert": expert,
                "expert_min": expert_min,
            }
            print(
                f"{variant:26s} strength {key:<7s} policy {mean:.2f}  expert min over tasks {expert_min:.2f}"
            )
    defaults = {
        name: {"strength": spec.strength, "per_task": dict(spec.task_strengths)}
        for name, spec in VARIANTS.items()
        if name != "nominal"
    }
    result = {
        "policy_fingerprint": fingerprint,
        "episodes_per_task": args.episodes,
        "expert_episodes_per_task": args.expert_episodes,
        "seed": args.seed,
        "variants": table,
        "defaults": defaults,
        "band": [0.3, 0.8],
        "expert_floor": 0.8,
    }
    write_json(args.out, result)


if __name__ == "__main__":
    main()
