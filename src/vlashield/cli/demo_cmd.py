"""``vla-shield demo``: the main job. Runs every pipeline stage that exists on the embedded benchmark.

Stages so far: the benchmark check (renderer, speed, scripted-expert success under every perturbation
family). Later stages (policy, collection, risk head, correction, shield, evaluation, report) append here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vlashield.cli.common import console, out, progress_bar, write_json


def add_parser(commands: argparse._SubParsersAction) -> None:
    demo = commands.add_parser(
        "demo", help="run the whole shield pipeline on the embedded benchmark", description=__doc__
    )
    demo.add_argument("--out", default="runs/demo", help="run folder (default: runs/demo)")
    demo.add_argument("--episodes", type=int, default=10, help="expert episodes per task and family")
    demo.set_defaults(run=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from vlashield.cli.env_cmd import check_table
    from vlashield.config import save_config
    from vlashield.rollout.check import CheckConfig, run_check

    run_dir = Path(args.out)
    cfg = CheckConfig(episodes=args.episodes)
    save_config(cfg, run_dir / "env_check.config.json")
    console.print(f"[bold]Stage 1/1: benchmark check[/bold] -> {run_dir / 'env_check.json'}")
    with progress_bar() as bar:
        job = bar.add_task("benchmark check", total=len(cfg.tasks) * len(cfg.families))
        report = run_check(cfg, progress=lambda what: bar.update(job, advance=1, description=what))
    write_json(run_dir / "env_check.json", report)
    out.print(check_table(report))
    return 0
