"""``vla-shield demo``: the main job. Runs every pipeline stage that exists on the embedded benchmark.

Stages so far:
1. benchmark check: renderer, speed, scripted-expert success under every perturbation family;
2. policy check: the shipped TinyVLA's closed-loop success per task, nominal and per family;
3. collection: the ``quick`` preset of labelled, perturbed episodes with six-site activations (Ray
   workers), split by layout into train/val/test;
4. Phase 1: linear probes and the injection layer, the risk head, calibration, the gate sweep and the
   SAFE-style baselines, all on the held-out test split (RUN/phase1/summary.md);
5. Phase 2: the PCA subspace and conceptors at the injection site (Figure 4), the residual flow and its
   two controls (Table 4), the site's potent / null split from the frozen policy's Jacobians on
   held-out episodes (RUN/phase1/corrector/), and the oracle-trigger rescue test (restored branches
   with and without each correction, RUN/phase1/rescue_rows.json);
6. shield tuning: candidate shields (the paper-faithful one, residual, replan, resample, retry, the
   handover ceiling) paired against the base policy on tuning seeds; the rule picks one (RUN/shield/);
7. paired closed-loop evaluation on held-out seeds of the chosen and the paper-faithful shield
   (RUN/closed_loop/<name>/closed_loop.json and .md): the closed-loop table ends the demo.
Later stages (the report) append here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vlashield.cli.collect_cmd import PRESET_NAMES
from vlashield.cli.common import console, out, with_progress, write_json


def add_parser(commands: argparse._SubParsersAction) -> None:
    demo = commands.add_parser(
        "demo",
        help="run the whole shield pipeline on the embedded benchmark",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_argument("--out", default="runs/demo", help="run folder (default: runs/demo)")
    demo.add_argument("--expert-episodes", type=int, default=10, help="expert episodes per task and family")
    demo.add_argument("--policy-episodes", type=int, default=10, help="policy episodes per task and family")
    demo.add_argument("--workers", type=int, default=2, help="worker processes for closed-loop episodes")
    demo.add_argument("--preset", default="quick", choices=PRESET_NAMES, help="collection size")
    demo.add_argument("--tune-episodes", type=int, default=1, help="tuning pairs per task and family")
    demo.add_argument("--eval-episodes", type=int, default=2, help="held-out pairs per task and family")
    demo.set_defaults(run=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from vlashield.cli.collect_cmd import dataset_table
    from vlashield.cli.correction_cmd import flow_table, rescue_table
    from vlashield.cli.env_cmd import check_table
    from vlashield.cli.policy_cmd import eval_table
    from vlashield.config import save_config
    from vlashield.correction.phase2 import run_fit_subspace, run_potent, run_train_flow
    from vlashield.correction.rescue import run_rescue
    from vlashield.evaluation.closed_loop import (
        EVAL_SEED,
        TUNE_SEED,
        ClosedLoopConfig,
        closed_loop_markdown,
        evaluate_shield,
    )
    from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
    from vlashield.evaluation.tuning import tune_shield
    from vlashield.policies.factory import load_policy
    from vlashield.risk.phase1 import run_phase1, too_small_for_phase1
    from vlashield.rollout.check import CheckConfig, run_check
    from vlashield.rollout.collect import PRESETS, collect
    from vlashield.rollout.dataset import RolloutDataset

    run_dir = Path(args.out)
    check_cfg = CheckConfig(episodes=args.expert_episodes)
    save_config(check_cfg, run_dir / "env_check.config.json")
    console.print(f"[bold]Stage 1/7: benchmark check[/bold] -> {run_dir / 'env_check.json'}")
    report = with_progress("benchmark check", lambda progress: run_check(check_cfg, progress=progress))
    write_json(run_dir / "env_check.json", report)
    out.print(check_table(report))

    eval_cfg = PolicyEvalConfig(episodes=args.policy_episodes, workers=args.workers)
    save_config(eval_cfg, run_dir / "policy_eval.config.json")
    console.print(f"[bold]Stage 2/7: policy check (shipped TinyVLA)[/bold] -> {run_dir / 'policy_eval.json'}")
    policy_report = with_progress(
        "policy episodes", lambda progress: evaluate_policy(eval_cfg, progress=progress)
    )
    write_json(run_dir / "policy_eval.json", policy_report)
    out.print(eval_table(policy_report))

    data_dir = run_dir / "dataset"
    collect_cfg = PRESETS[args.preset]
    console.print(f"[bold]Stage 3/7: collection ({args.preset} preset)[/bold] -> {data_dir}")
    with_progress(
        "episodes", lambda progress: collect(collect_cfg, data_dir, workers=args.workers, progress=progress)
    )
    dataset = RolloutDataset(data_dir, verify=True)
    splits = dataset.split()
    info = dataset.info()
    write_json(run_dir / "dataset_info.json", info)
    out.print(dataset_table(info))
    out.print(", ".join(f"{k}: {len(v)} episodes" for k, v in splits.items()))

    phase1_dir = run_dir / "phase1"
    console.print(
        f"[bold]Stage 4/7: Phase 1 (probes, risk head, calibration, gate, baselines)[/bold] -> {phase1_dir}"
    )
    reason = too_small_for_phase1(dataset)
    if reason is not None:
        console.print(f"Phase 1 skipped: the {args.preset} collection is too small: {reason}")
        return 0
    with_progress(
        "risk head epochs",
        lambda progress: run_phase1(
            dataset, phase1_dir, progress=lambda name: console.print(f"  {name}"), epoch_progress=progress
        ),
    )
    out.print((phase1_dir / "summary.md").read_text())

    console.print(
        "[bold]Stage 5/7: Phase 2 (subspace, conceptors, residual flow, potent split, rescue test)[/bold] -> "
        f"{phase1_dir}"
    )
    policy = load_policy()
    subspace = run_fit_subspace(dataset, phase1_dir)["subspace"]
    flows = run_train_flow(dataset, phase1_dir)["flows"]
    potent = with_progress(
        "held-out episodes",
        lambda progress: run_potent(dataset, phase1_dir, policy, per_task=1, progress=progress),
    )["potent"]
    out.print(
        f"{subspace['site']}: {subspace['n_components']} components explain "
        f"{subspace['explained_variance']:.3f} of the variance; conceptor quotas "
        + ", ".join(f"{n} {q:.2f}" for n, q in subspace["quota"].items())
        + f"; potent rank {potent['rank']} of {potent['width']}, holding "
        f"{potent['variance_fraction_site']:.2f} of the site's variance"
    )
    out.print(flow_table(flows))
    rescue = with_progress(
        "rescue-test restore points",
        lambda progress: run_rescue(dataset, phase1_dir, policy, progress=progress),
    )["rescue"]
    out.print(rescue_table(rescue))

    shield_dir = run_dir / "shield"
    console.print(f"[bold]Stage 6/7: shield tuning on tuning seeds[/bold] -> {shield_dir}")
    tune_cfg = ClosedLoopConfig(episodes=args.tune_episodes, seed=TUNE_SEED)
    tuning = with_progress(
        "tuning pairs (per candidate)",
        lambda progress: tune_shield(
            phase1_dir,
            dataset,
            policy,
            tune_cfg,
            shield_dir,
            workers=args.workers,
            progress=lambda name, done, total: progress(done, total),
        ),
    )
    out.print(f"chosen on tuning seeds: {tuning['chosen']} ({tuning['rule']})")

    console.print(f"[bold]Stage 7/7: paired closed-loop evaluation on held-out seeds[/bold] -> {run_dir}")
    eval_cfg = ClosedLoopConfig(episodes=args.eval_episodes, seed=EVAL_SEED)
    shields = {
        f"chosen ({tuning['chosen']})": shield_dir / "shield",
        "paper-faithful": shield_dir / "candidates" / "paper" / "shield",
    }
    for name, folder in shields.items():
        report = with_progress(
            f"{name} shield pairs",
            lambda progress, folder=folder, name=name: evaluate_shield(
                folder,
                eval_cfg,
                run_dir / "closed_loop" / name.split()[0],
                workers=args.workers,
                base_cache=run_dir / "closed_loop" / "base_pairs.jsonl",
                progress=progress,
            ),
        )
        rows = [r for r in report["rows"] if r["task"] == "all"]
        out.print(closed_loop_markdown(rows, f"Closed loop, {name} shield"))
    return 0
