"""Tune perturbation strengths on the learned policy: success per family at a grid of strengths.

    python benchmarks/perturbation_strengths.py [--episodes 6] [--families action_noise,...] [--out F]

The issue's band: unshielded success between 0.3 and 0.8 per family, averaged over tasks, so that there
are failures to predict and successes to protect. The chosen defaults live in
``vlashield.envs.perturbations.VARIANTS``; this script records the evidence behind them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlashield.config import atomic_write_text
from vlashield.envs.perturbations import VARIANTS
from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
from vlashield.policies.tinyvla import load_policy

GRID = {
    "action_noise": (0.2, 0.4, 0.6),
    "joint_noise": (0.002, 0.005, 0.01),
    "image_blur": (2.0, 4.0, 8.0, 12.0, 16.0),
    "camera_shift": (5.0, 10.0, 15.0, 20.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per task and strength")
    parser.add_argument("--seed", type=int, default=800_000)
    parser.add_argument("--families", default=",".join(GRID))
    parser.add_argument("--out", default="benchmarks/results/perturbation_strengths.json")
    args = parser.parse_args()
    previous = Path(args.out)
    # Families not asked for this time keep their earlier measurements (same file, seeds and policy).
    fingerprint = load_policy(args.policy).fingerprint()
    earlier = json.loads(previous.read_text()) if previous.exists() else {}
    same_policy = earlier.get("policy_fingerprint") == fingerprint
    table: dict[str, dict[str, dict]] = earlier["grid"] if same_policy else {}
    for family in args.families.split(","):
        table[family] = {}
        for strength in GRID[family]:
            cfg = PolicyEvalConfig(
                policy=args.policy,
                families=(family,),
                episodes=args.episodes,
                seed=args.seed,
                strengths={family: strength},
            )
            report = evaluate_policy(cfg)[family]
            mean = report.pop("mean")
            table[family][str(strength)] = {"mean": mean, "per_task": report}
            print(f"{family:13s} strength {strength:<6g} mean success {mean:.2f}")
    defaults = {name: spec.strength for name, spec in VARIANTS.items() if name.endswith("/continuous")}
    result = {
        "policy_fingerprint": fingerprint,
        "episodes_per_task": args.episodes,
        "seed": args.seed,
        "grid": table,
        "defaults": defaults,
        "band": [0.3, 0.8],
    }
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
