"""``vla-shield env {check,list}``: the embedded benchmark."""

from __future__ import annotations

import argparse
import json

from rich.table import Table

from vlashield import seeds
from vlashield.cli.common import command_group, out, task_list, with_progress
from vlashield.io import write_json


def add_parser(commands: argparse._SubParsersAction) -> None:
    sub = command_group(commands, "env", "the embedded Meta-World benchmark", __doc__)

    check = sub.add_parser(
        "check",
        help="renderer, steps/s and scripted-expert success per task and perturbation family",
        description="Measure the renderer, rendered steps/s per task, and scripted-expert success "
        "under nominal conditions and each perturbation family at its default strength.",
    )
    check.add_argument("--tasks", type=task_list, help="comma-separated tasks (default: the five-task suite)")
    check.add_argument("--episodes", type=int, default=10, help="seeded episodes per task and family")
    check.add_argument("--seed", type=int, default=seeds.CHECK.first, help="first episode seed")
    check.add_argument("--speed-steps", type=int, default=300, help="rendered steps timed per task")
    check.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    check.add_argument("--out", help="also write the JSON report to this file")
    check.set_defaults(run=run_check)

    listing = sub.add_parser(
        "list", help="tasks and perturbation variants", description="List tasks and variants."
    )
    listing.set_defaults(run=run_list)


def check_table(report: dict) -> Table:
    families = list(report["expert_success"])
    table = Table(
        title=f"Benchmark check (renderer {report['renderer']}, {report['image_size']}px, "
        f"{report['episodes']} expert episodes per cell)"
    )
    table.add_column("task")
    table.add_column("steps/s", justify="right")
    for family in families:
        table.add_column(family, justify="right")
    for task, speed in report["steps_per_s"].items():
        cells = [f"{report['expert_success'][f][task]['success_rate']:.2f}" for f in families]
        table.add_row(task, f"{speed:.0f}", *cells)
    return table


def run_check(args: argparse.Namespace) -> int:
    from vlashield.rollout.check import CheckConfig
    from vlashield.rollout.check import run_check as check

    cfg = CheckConfig(episodes=args.episodes, seed=args.seed, speed_steps=args.speed_steps)
    if args.tasks:
        cfg.tasks = args.tasks
    if cfg.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {cfg.episodes}")
    report = with_progress("benchmark check", lambda progress: check(cfg, progress=progress))
    if args.out:
        write_json(args.out, report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        out.print(check_table(report))
    return 0


def run_list(args: argparse.Namespace) -> int:
    from vlashield.envs import KINDS, TASKS, VARIANTS

    tasks = Table(title="Tasks")
    for col in ("task", "Meta-World env", "horizon", "instruction"):
        tasks.add_column(col)
    for spec in TASKS.values():
        tasks.add_row(spec.name, spec.env_name, str(spec.max_steps), spec.instructions[0])
    variants = Table(title="Perturbation variants")
    for col in ("variant", "stage", "strength", "schedule"):
        variants.add_column(col)
    for name, variant in VARIANTS.items():
        if variant.parts:  # a combination: its parts at their own strengths
            variants.add_row(name, "-", " + ".join(variant.parts), "-")
            continue
        stage = KINDS[variant.family].stage or "-"
        per_task = "".join(f", {task} {value:g}" for task, value in variant.task_strengths)
        variants.add_row(name, stage, f"{variant.strength:g}{per_task}", str(variant.schedule))
    out.print(tasks, variants)
    return 0
