"""Tune perturbation strengths: the learned policy's and the scripted expert's success at a grid of strengths.

    python benchmarks/perturbation_strengths.py [--episodes 6] [--variants joint_noise/continuous,...]
        [--defaults-only]
    python benchmarks/perturbation_strengths.py --suite corruptions --episodes 4
    python benchmarks/perturbation_strengths.py --suite action_domain --episodes 4 --expert-episodes 4
    python benchmarks/perturbation_strengths.py --policy smolvla:RUN/final --tasks libero_goal/1,... \
        --out benchmarks/results/perturbation_strengths_libero.json

The band: the learned policy's success between 0.3 and 0.8 per variant, averaged over tasks, so that there
are failures to predict and successes to protect; and the scripted expert, which reads the true state,
still at >= 0.8 on every task, so that the failures are ones a controller could have avoided (a
perturbation that defeats every controller tells nothing about a shield). The chosen defaults live in
``vlashield.envs.perturbations.VARIANTS``; this script records the evidence behind them. Variants not
asked for keep their earlier rows (same file, seeds and policy).

``--suite corruptions`` measures the corruption suite (``STRENGTH_GRIDS["corruptions"]`` of
``vlashield.envs.perturbations``, three severities each, light to strong) into
``benchmarks/results/corruption_strengths.json``; its ``chosen`` names, per variant, the severity the rule
picks: of those whose mean success lies in the band, the one nearest the band's middle;
where none does (the policy shrugs the corruption off, or every severity defeats it), the one nearest the
band, flagged ``in_band: false``; severities the expert no longer solves (below 0.8 on a task) are never
picked. The image corruptions leave the state-based expert untouched, so its floor holds by construction
there (still measured). A combination is measured at its parts' defaults. ``--suite action_domain``
measures the action-expert-domain variants past Table 1 (``STRENGTH_GRIDS["action_domain"]``,
``vlashield.envs.action_domain``) into ``benchmarks/results/action_domain_strengths.json`` by the same
rule. ``--tasks`` measures other tasks (LIBERO's bowl tasks: the bowl expert is the expert half), on the
seed block's layouts (``seeds.STRENGTHS`` is a tuning block: LIBERO's tuning layouts).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlashield import seeds
from vlashield.cli.common import task_list
from vlashield.envs.perturbations import STRENGTH_GRIDS, VARIANTS
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
from vlashield.io import code_version, write_json
from vlashield.policies.factory import load_policy
from vlashield.rollout.check import expert_success

SUITES = {
    "table1": (STRENGTH_GRIDS["table1"], "benchmarks/results/perturbation_strengths.json"),
    "corruptions": (STRENGTH_GRIDS["corruptions"], "benchmarks/results/corruption_strengths.json"),
    "action_domain": (STRENGTH_GRIDS["action_domain"], "benchmarks/results/action_domain_strengths.json"),
}
BAND = (0.3, 0.8)
EXPERT_FLOOR = 0.8


def chosen(rows: dict[str, dict]) -> dict:
    """The severity the rule picks among ``rows`` (strength key -> row with ``mean`` and ``expert_min``),
    see the doc; only severities the expert still solves (>= EXPERT_FLOOR on every task) are candidates."""
    graded = {
        float(k): r["mean"] for k, r in rows.items() if k != "default" and r["expert_min"] >= EXPERT_FLOOR
    }
    if not graded:
        return {}
    inside = {k: m for k, m in graded.items() if BAND[0] <= m <= BAND[1]}

    def distance(strength: float) -> float:  # to the band's middle, or (outside it) to the band
        mean = graded[strength]
        return abs(mean - sum(BAND) / 2) if inside else min(abs(mean - BAND[0]), abs(mean - BAND[1]))

    strength = min(inside or graded, key=distance)
    return {"strength": strength, "mean": graded[strength], "in_band": bool(inside)}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--tasks", type=task_list, default=DEFAULT_TASKS, help="default: the five-task suite")
    parser.add_argument("--episodes", type=int, default=6, help="policy episodes per task and strength")
    parser.add_argument(
        "--expert-episodes", type=int, default=10, help="expert episodes per task and strength"
    )
    parser.add_argument("--seed", type=int, default=seeds.STRENGTHS.first)
    parser.add_argument("--suite", choices=tuple(SUITES), default="table1")
    parser.add_argument("--variants", help="a comma-separated subset of the suite's grid (default: all)")
    parser.add_argument("--defaults-only", action="store_true", help="measure only the shipped defaults")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="default: the suite's results file")
    args = parser.parse_args()
    grid_of, default_out = SUITES[args.suite]
    args.out = args.out or default_out
    args.variants = args.variants or ",".join(grid_of)
    previous = Path(args.out)
    fingerprint = load_policy(args.policy).fingerprint()
    earlier = json.loads(previous.read_text()) if previous.exists() else {}
    tasks = list(args.tasks)  # earlier rows are kept only for the same policy and tasks
    same = (
        earlier.get("policy_fingerprint") == fingerprint
        and earlier.get("tasks", list(DEFAULT_TASKS)) == tasks
        and "variants" in earlier
    )
    table: dict[str, dict[str, dict]] = earlier["variants"] if same else {}
    for variant in args.variants.split(","):
        table[variant] = {} if not args.defaults_only else table.get(variant, {})
        grid = () if args.defaults_only else grid_of[variant]
        spec = VARIANTS[variant]
        # None: the shipped defaults, per task where they differ (a grid point already when it holds them)
        same_default = not spec.task_strengths and spec.strength in grid
        for strength in (*grid, *(() if same_default else (None,))):
            cfg = PolicyEvalConfig(
                policy=args.policy,
                tasks=args.tasks,
                families=(variant,),
                episodes=args.episodes,
                seed=args.seed,
                strengths={} if strength is None else {variant: strength},
                workers=args.workers,
            )
            report = evaluate_policy(cfg)[variant]
            mean = report.pop("mean")
            expert = expert_success(
                variant, args.expert_episodes, args.seed, strength=strength, tasks=args.tasks
            )
            expert_min = min(r["success_rate"] for r in expert.values())
            key = "default" if strength is None else str(strength)
            table[variant][key] = {
                "mean": mean,
                "per_task": report,
                "expert": expert,
                "expert_min": expert_min,
            }
            print(
                f"{variant:26s} strength {key:<7s} policy {mean:.2f}  expert min over tasks {expert_min:.2f}",
                flush=True,
            )
            partial = {"partial": True, "variants": table, "policy_fingerprint": fingerprint, "tasks": tasks}
            write_json(args.out, partial)
    for name, rows in table.items():  # a default on the grid is that grid point: no row of its own
        spec = VARIANTS[name]
        if not spec.task_strengths and str(spec.strength) in rows:
            rows.pop("default", None)
    defaults = {
        name: {"strength": spec.strength, "per_task": dict(spec.task_strengths), "parts": list(spec.parts)}
        for name, spec in VARIANTS.items()
        if name in grid_of
    }
    result = {
        "policy_fingerprint": fingerprint,
        "tasks": tasks,
        "code": code_version(),
        "episodes_per_task": args.episodes,
        "expert_episodes_per_task": args.expert_episodes,
        "seed": args.seed,
        "variants": table,
        "defaults": defaults,
        "band": list(BAND),
        "expert_floor": EXPERT_FLOOR,
        "chosen": {name: chosen(rows) for name, rows in table.items()},
    }
    write_json(args.out, result)


if __name__ == "__main__":
    main()
