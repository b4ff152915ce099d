"""Closed-loop targets of the shield: the tuned shield, the paper-faithful one, the handover ceiling and the
always-on version of the chosen remedy, each paired against the base policy on held-out seeds.

    python benchmarks/closed_loop.py --data DATA --run RUN --out DIR [--tune-episodes 3] [--episodes 20]

1. ``tune_shield`` on tuning seeds (5,000,000+, ``--tune-episodes`` pairs per task and family) chooses a
   candidate by its rule (evaluation/tuning.py); nothing of the evaluation seeds is seen;
2. every arm is evaluated once on evaluation seeds (``--eval-seed``, 6,000,000+ by default, ``--episodes``
   pairs per task and family), the base arms shared; the handover arm is the ceiling at the chosen
   candidate's gate level;
3. ``benchmarks/results/closed_loop.json``: each arm's family rows, and every target with its figures.

Resumable: rerun the same command and finished pairs are kept.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

from vlashield import seeds
from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
from vlashield.evaluation.tuning import tune_shield
from vlashield.io import code_version, write_json
from vlashield.policies.factory import load_policy
from vlashield.rollout.dataset import RolloutDataset
from vlashield.shield import build_shield, load_shield, save_shield

EXPERT_FAMILIES = ("action_noise", "joint_noise")


def same_shield(a: Path, b: Path) -> bool:
    """Whether two shield folders hold the same configuration (the parts come from the same run)."""
    return json.loads((a / "shield.json").read_text()) == json.loads((b / "shield.json").read_text())


def family_rows(report: dict) -> dict[str, dict]:
    return {r["perturbation"]: r for r in report["rows"] if r["task"] == "all"}


def targets(arms: dict[str, dict[str, dict]]) -> dict:
    best, ceiling, always = arms["chosen"], arms["handover"], arms.get("always_on")
    out = {}
    for family, r in best.items():
        if family == "nominal":
            continue
        headroom = ceiling[family]["delta_sr"]  # handover - base on the handover arm's own pairs
        out[family] = {
            "delta_sr": r["delta_sr"],
            "delta_ci95": r["delta_ci95"],
            "p_value": r["p_value"],
            "rescues": r["rescues"],
            "harms": r["harms"],
            "headroom": headroom,
            "headroom_fraction": r["delta_sr"] / headroom if headroom > 0 else None,
            "met_headroom_third": headroom <= 0 or r["delta_sr"] >= headroom / 3,
        }
        if family in EXPERT_FAMILIES:
            out[family]["met_delta_0.10_p_0.05"] = r["delta_sr"] >= 0.10 and r["p_value"] < 0.05
            out[family]["met_harms_quarter"] = r["harms"] <= r["rescues"] / 4
    if "nominal" in best:
        out["nominal"] = {
            "delta_sr": best["nominal"]["delta_sr"],
            "met": best["nominal"]["delta_sr"] >= -0.02,
        }
    if always is None:
        out["gated_vs_always_on"] = "not measured: no always-on arm was evaluated"
    else:
        out["gated_vs_always_on"] = {
            f: {
                "gated_sr": best[f]["shield_sr"],
                "always_on_sr": always[f]["shield_sr"],
                "always_on_ci95": always[f]["shield_ci95"],
                "calls_ratio": best[f]["policy_calls_per_step"] / always[f]["policy_calls_per_step"],
                "met": always[f]["shield_ci95"][0] <= best[f]["shield_sr"]
                and best[f]["policy_calls_per_step"] <= 0.5 * always[f]["policy_calls_per_step"],
            }
            for f in best
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="the run's split rollout dataset")
    parser.add_argument("--run", required=True, help="Phase 1/2 run folder")
    parser.add_argument("--out", required=True, help="work folder (tuning, pairs)")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--tune-episodes", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20, help="pairs per task and family, chosen shield")
    parser.add_argument(
        "--other-episodes", type=int, help="pairs per task and family of the other arms (default: --episodes)"
    )
    parser.add_argument(
        "--eval-seed",
        type=int,
        default=seeds.EVALUATE.first,
        help="first evaluation seed; a re-measurement after a method change takes a fresh block",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--result", default="benchmarks/results/closed_loop.json")
    parser.add_argument(
        "--no-always-on", action="store_true", help="skip the always-on arm (its target is then not measured)"
    )
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    out, started = Path(args.out), time.time()
    policy = load_policy(args.policy)

    def progress(name):
        return lambda done, total: print(
            f"{name}: {done}/{total} ({time.time() - started:.0f} s)", flush=True
        )

    tune_cfg = ClosedLoopConfig(policy=args.policy, episodes=args.tune_episodes, seed=seeds.TUNE.first)
    tuning = tune_shield(
        args.run,
        RolloutDataset(args.data),
        policy,
        tune_cfg,
        out / "tune",
        workers=args.workers,
        progress=lambda n, d, t: progress(f"tune {n}")(d, t),
    )
    handover = "handover" if tuning["chosen_level"] == "val" else f"handover@{tuning['chosen_level']}"
    shields = {
        "chosen": out / "tune" / "shield",
        "paper": out / "tune" / "candidates" / "paper" / "shield",
        "handover": out / "tune" / "candidates" / handover / "shield",  # the ceiling at the chosen level
    }
    chosen = load_shield(shields["chosen"], policy)
    if chosen.config.actuators.remedies() and not args.no_always_on:
        config = copy.deepcopy(chosen.config)
        config.gate.always_on = True
        save_shield(build_shield(args.run, policy, config), out / "always_on" / "shield", args.run)
        shields["always_on"] = out / "always_on" / "shield"
    eval_cfg = ClosedLoopConfig(policy=args.policy, episodes=args.episodes, seed=args.eval_seed)
    other_cfg = copy.deepcopy(eval_cfg)
    other_cfg.episodes = args.other_episodes or args.episodes  # the first seeds of the chosen arm's pairs
    arms, same_as = {}, {}
    for name, folder in shields.items():
        twin = next((n for n in arms if same_shield(shields[n], folder)), None)
        if twin is not None:  # e.g. the rule chose the paper-faithful shield: one evaluation serves both
            arms[name], same_as[name] = arms[twin], twin
            continue
        report = evaluate_shield(
            folder,
            eval_cfg if name == "chosen" else other_cfg,
            out / f"eval_{args.eval_seed}" / name,
            workers=args.workers,
            base_cache=out / f"eval_base_pairs_{args.eval_seed}.jsonl",
            progress=progress(f"evaluate {name}"),
        )
        arms[name] = family_rows(report)
    result = {
        "data": RolloutDataset(args.data).provenance(),
        "tuning": tuning,
        "evaluation_seeds": {
            "first": args.eval_seed,
            "pairs_per_task_and_family": {"chosen": args.episodes, "others": other_cfg.episodes},
        },
        "arms": {name: list(rows.values()) for name, rows in arms.items()},
        "same_shield_as": same_as,
        "targets": targets(arms),
        "seconds_this_call": round(time.time() - started),  # a resumed call counts only its own work
    }
    print(json.dumps(result["targets"], indent=2))
    result["code"] = code
    write_json(args.result, result)


if __name__ == "__main__":
    main()
