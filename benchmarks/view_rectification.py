"""A vision-upstream remedy, closed loop: the tuned shield with view rectification (turns and blurs undone)
added, paired against the base policy on held-out seeds, beside the same shield without it.

    python benchmarks/view_rectification.py --shield TUNE/shield --tuning TUNE --out DIR [--episodes 20]
        [--eval-seed 6400000] [--workers 2]

TUNE: a ``tune-shield`` folder (its tuning.json, base pairs and chosen shield); SHIELD: a shield folder
without view rectification (TUNE/shield, or the candidate the rectifier is added to). ``fit_view``
(references from nominal first images at seeds 9,000,000+) turns back the wrist camera ``gripperPOV`` and
deblurs every camera; the corner camera is not turned back, since its change under ``camera_shift`` is an
orbit whose parallax no homography undoes. These settings were chosen on probe seeds (the turn's camera,
fill and 3 degree threshold on 8,000,000+, the Wiener filter's noise-to-signal ratio on 8,100,000+;
re-measured by benchmarks/view_probes.py), none of the seeds below.

1. Tuning: the chosen shield + rectifier is evaluated on TUNE's tuning seeds (base arms from its cache)
   and put beside TUNE's candidates under tune-shield's rule (``choose``); the chosen name is recorded.
2. Held-out seeds (``--eval-seed``+, ``--episodes`` pairs per task and family, base arms shared): ``view``
   (the shield + rectifier) on every family; ``shield`` (the shield alone) on image_blur and camera_shift,
   to attribute the difference. Per family: Delta SR with Newcombe's interval, exact McNemar p, rescues /
   harms, the gate's per-step FPR and ``fpr_any`` (view-rectified steps counted as acting), pairs
   rectified, calls and ms per step, over tasks and per task. ``benchmarks/results/view_rectification.json``,
   the pairs behind it (task, family, seed, both arms' outcomes and lengths, what the rectifier kept) in
   ``view_rectification_pairs.jsonl`` beside it.

Targets: vision-upstream Delta SR >= +0.05; over all perturbed families mean Delta SR >= +0.10
at per-step FPR <= 0.05.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from vlashield import seeds
from vlashield.config import config_to_dict
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.evaluation.closed_loop import (
    PAIRS,
    ClosedLoopConfig,
    evaluate_shield,
    pair_outcomes,
    pairs_row,
)
from vlashield.evaluation.tuning import choose, summarise
from vlashield.io import code_version, read_jsonl, wall_times, write_json, write_jsonl
from vlashield.policies.factory import load_policy
from vlashield.rectification.view import ViewConfig, ViewRectifier, fit_summary, fit_view
from vlashield.shield import load_shield, with_view

KEYS = ("n", "shield_sr", "base_sr", "delta_sr", "delta_ci95", "rescues", "harms", "p_value", "fpr",
        "fpr_any", "rectified", "policy_calls_per_step", "ms_per_step")  # fmt: skip


def evaluate(shield_dir: Path, cfg: ClosedLoopConfig, out: Path, cache: Path, workers: int, label: str):
    started = time.time()
    return evaluate_shield(
        shield_dir,
        cfg,
        out,
        workers=workers,
        base_cache=cache,
        progress=lambda d, t: print(f"{label}: {d}/{t} ({time.time() - started:.0f} s)", flush=True),
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--shield", required=True, help="the shield folder to add view rectification to")
    parser.add_argument("--tuning", required=True, help="the tune-shield folder SHIELD was chosen in")
    parser.add_argument("--out", required=True)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation pairs per task and family")
    parser.add_argument("--eval-seed", type=int, default=seeds.SAMPLES["view_rectification_blur"].first)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--name", help="the view candidate's name at tuning (default: TUNE's choice + view)")
    parser.add_argument("--result", default="benchmarks/results/view_rectification.json")
    args = parser.parse_args()
    started, out, tuning_dir = time.time(), Path(args.out), Path(args.tuning)
    fresh = not out.exists()  # no pairs to resume from
    policy = load_policy(args.policy)
    tasks = tuple(args.tasks.split(","))
    view_dir = out / "view" / "shield"
    if load_shield(args.shield, policy).view is not None:
        raise SystemExit(f"{args.shield} rectifies views already: pass the shield without it")
    if not (view_dir / "shield.json").exists():
        with_view(args.shield, fit_view(policy, tasks, ViewConfig()), view_dir, policy)
    view = ViewRectifier.from_pretrained(view_dir)

    # 1. the view candidate on the tuning seeds, beside tune-shield's candidates, under the same rule
    tuning = json.loads((tuning_dir / "tuning.json").read_text())
    tune_cfg = ClosedLoopConfig(
        policy=args.policy,
        tasks=tasks,
        episodes=tuning["seeds"]["pairs_per_cell"],
        seed=tuning["seeds"]["first"],
    )
    name = args.name or f"{tuning['chosen']}+view"
    tuned = evaluate(view_dir, tune_cfg, out / "tune", tuning_dir / "base_pairs.jsonl", args.workers, "tune")
    summaries = tuning["candidates"] | {name: summarise(tuned["rows"])}
    chosen = choose(summaries)
    print(f"tuning seeds: {name} {summaries[name]}; the rule chooses {chosen}", flush=True)

    # 2. held-out seeds: the view shield on every family, the shield alone on camera_shift
    cfg = ClosedLoopConfig(policy=args.policy, tasks=tasks, episodes=args.episodes, seed=args.eval_seed)
    cache = out / "base_pairs.jsonl"
    arms: dict[str, dict[str, dict]] = {}
    per_task: dict[str, list[dict]] = {}
    pairs: list[dict] = []  # every arm's pairs in the compact form the results file keeps
    raw: dict[str, list[dict]] = {}  # each arm's pairs as evaluate_shield stored them
    for arm, shield_dir, families in (
        ("view", view_dir, cfg.families),
        ("shield", Path(args.shield), ("image_blur", "camera_shift")),
    ):
        report = evaluate(
            shield_dir, dataclasses.replace(cfg, families=families), out / arm, cache, args.workers, arm
        )
        arms[arm] = {r["perturbation"]: {k: r[k] for k in KEYS} for r in report["rows"] if r["task"] == "all"}
        per_task[arm] = [{"task": r["task"], "perturbation": r["perturbation"], **{k: r[k] for k in KEYS}}
                         for r in report["rows"] if r["task"] != "all"]  # fmt: skip
        raw[arm] = read_jsonl(out / arm / PAIRS)
        pairs += [{"arm": arm, **row} for row in pair_outcomes(raw[arm])]
        print(
            arm,
            json.dumps({f: (r["delta_sr"], r["delta_ci95"], r["rectified"]) for f, r in arms[arm].items()}),
        )
    perturbed = [r for f, r in arms["view"].items() if f != "nominal"]
    # the perturbed families' pairs as one paired comparison: with equal pairs per family its Delta SR is
    # the mean of the families'
    pooled_row = pairs_row("all", "perturbed", [p for p in raw["view"] if p["family"] != "nominal"])
    pooled = {k: pooled_row[k] for k in ("n", "rescues", "harms", "delta_sr", "delta_ci95", "p_value")}
    pairs_file = Path(args.result).with_name(Path(args.result).stem + "_pairs.jsonl")
    write_jsonl(pairs_file, pairs)  # every pair behind the rows: task, family, seed, both outcomes
    result = {
        "tuning": {"seeds": tuning["seeds"], "candidate": name, "summary": summaries[name], "chosen": chosen},
        "seeds": {"first": args.eval_seed, "pairs_per_cell": args.episodes, "tasks": list(tasks)},
        "view_fit": {
            "config": config_to_dict(view.config),
            "fovy": view.fovy,
            "mask_kept": fit_summary(view),
        },
        "arms": arms,
        "per_task": per_task,
        "pairs_file": pairs_file.name,
        "mean_delta_perturbed": float(np.mean([r["delta_sr"] for r in perturbed])),
        "pooled_perturbed": pooled,
        "mean_fpr_perturbed": float(np.mean([r["fpr"] or 0.0 for r in perturbed])),
        "mean_fpr_any_perturbed": float(np.mean([r["fpr_any"] or 0.0 for r in perturbed])),
        **wall_times(args.result, time.time() - started, fresh),
        "code": code_version(),
    }
    result["targets"] = {
        "camera_shift_delta_ge_0.05": arms["view"]["camera_shift"]["delta_sr"] >= 0.05,
        "image_blur_delta_ge_0.05": arms["view"]["image_blur"]["delta_sr"] >= 0.05,
        "mean_delta_perturbed_ge_0.10_at_fpr_le_0.05": result["mean_delta_perturbed"] >= 0.10
        and result["mean_fpr_perturbed"] <= 0.05,
        "the_same_with_its_interval_above_0.10": pooled["delta_ci95"][0] >= 0.10
        and result["mean_fpr_perturbed"] <= 0.05,
    }
    write_json(Path(args.result), result)
    print(
        json.dumps(
            {
                k: result[k]
                for k in (
                    "tuning",
                    "mean_delta_perturbed",
                    "pooled_perturbed",
                    "mean_fpr_perturbed",
                    "targets",
                )
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
