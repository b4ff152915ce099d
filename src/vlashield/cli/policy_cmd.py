"""``vla-shield policy {train,eval}``: behaviour-clone a policy on demonstrations (TinyVLA, or LeRobot's
SmolVLA with ``--kind smolvla``) and measure its success."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.table import Table

from vlashield import seeds
from vlashield.cli.common import command_group, console, out, progress_bar, task_list, with_progress
from vlashield.io import write_json


def add_parser(commands: argparse._SubParsersAction) -> None:
    sub = command_group(commands, "policy", "train and evaluate a policy", __doc__)

    train = sub.add_parser(
        "train",
        help="behaviour-clone TinyVLA or SmolVLA on expert demonstrations (resumable)",
        description="Train a policy by flow matching on demos (Meta-World or LIBERO: cameras, state and "
        "action sizes are the demos'); rerun to resume.",
    )
    train.add_argument("--data", required=True, help="comma-separated demonstration folders")
    train.add_argument("--out", required=True, help="run folder (checkpoints, log, final/)")
    train.add_argument("--kind", choices=("tinyvla", "smolvla"), default="tinyvla")
    train.add_argument("--steps", type=int, default=7_000)
    train.add_argument("--batch-size", type=int, default=None, help="default: 64 TinyVLA, 32 SmolVLA")
    train.add_argument("--lr", type=float, default=None, help="default: 5e-4 TinyVLA, 1e-3 SmolVLA")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threads", type=int, default=2, help="torch threads for training")
    train.add_argument("--keep-every", type=int, default=0, help="also keep the policy every N steps")
    train.add_argument("--init", default="", help="policy folder to fine-tune from (weights and config)")
    train.add_argument(
        "--size",
        default="tiny",
        help="SmolVLA: the architecture built without --init (a preset of policies.smolvla.offline)",
    )
    train.set_defaults(run=run_train)

    ev = sub.add_parser(
        "eval",
        help="closed-loop success per task and perturbation family, Wilson 95%% CIs",
        description="Evaluate a policy over N seeded episodes per task and family "
        "(seeds S, S+1, ...); writes DIR/policy_eval.json.",
    )
    ev.add_argument("--policy", default="pretrained", help="TinyVLA folder (default: the shipped weights)")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=seeds.POLICY_EVAL.first)
    ev.add_argument("--out", required=True, help="output folder")
    ev.add_argument("--tasks", type=task_list, help="comma-separated tasks (default: the five-task suite)")
    ev.add_argument("--families", help="comma-separated families (default: nominal and all four)")
    ev.add_argument(
        "--strength",
        action="append",
        default=[],
        metavar="FAMILY=S",
        help="override a family's default strength (repeatable)",
    )
    ev.add_argument("--workers", type=int, default=2)
    ev.set_defaults(run=run_eval)


def train_config(args: argparse.Namespace):
    """The trainer's config of ``--kind`` from the flags (the config's own defaults where none is given)
    and the function that trains it."""
    given = {"batch_size": args.batch_size, "lr": args.lr}
    common = {
        "data": tuple(d for d in args.data.split(",") if d),
        "steps": args.steps,
        "seed": args.seed,
        "threads": args.threads,
        "init": args.init,
        "keep_every": args.keep_every,
        **{k: v for k, v in given.items() if v is not None},
    }
    if args.kind == "smolvla":
        from vlashield.policies.smolvla.offline import SIZES
        from vlashield.training.smolvla import SmolVLATrainConfig, train_smolvla

        if args.size not in SIZES:
            raise ValueError(f"unknown SmolVLA size {args.size!r}; valid: {', '.join(SIZES)}")
        return SmolVLATrainConfig(policy=SIZES[args.size], **common), train_smolvla
    from vlashield.training.tinyvla import TrainConfig, train

    return TrainConfig(**common), train


def run_train(args: argparse.Namespace) -> int:
    cfg, train = train_config(args)
    with progress_bar() as bar:
        job = bar.add_task("training", total=cfg.steps)

        def progress(step: int, loss: float) -> None:
            # the loss in the description at the log's cadence: a new description is a new line in a log
            shown = f"training loss {loss:.4f}" if step % cfg.log_every == 0 or step == 1 else None
            bar.update(job, completed=step, description=shown)

        final = train(cfg, args.out, progress=progress)
    out.print(f"policy saved to {final}")
    return 0


def eval_table(report: dict) -> Table:
    families = [f for f in report if f != "config"]
    tasks = [t for t in report[families[0]] if t != "mean"]
    table = Table(title="Policy success rate [Wilson 95% CI]")
    table.add_column("task")
    for family in families:
        table.add_column(family, justify="right")
    for task in tasks:
        cells = [report[f][task] for f in families]
        table.add_row(
            task, *(f"{c['success_rate']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]" for c in cells)
        )
    table.add_row("mean", *(f"{report[f]['mean']:.2f}" for f in families))
    return table


def run_eval(args: argparse.Namespace) -> int:
    from vlashield.envs.perturbations import FAMILIES
    from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy

    strengths = {}
    for item in args.strength:
        family, _, value = item.partition("=")
        if family not in FAMILIES or not value:
            raise ValueError(f"--strength expects FAMILY=S with FAMILY in {list(FAMILIES)}, got {item!r}")
        strengths[family] = float(value)
    cfg = PolicyEvalConfig(
        policy=args.policy, episodes=args.episodes, seed=args.seed, workers=args.workers, strengths=strengths
    )
    if args.tasks:
        cfg.tasks = args.tasks
    if args.families:
        cfg.families = tuple(f.strip() for f in args.families.split(","))
        unknown = [f for f in cfg.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"unknown families {unknown}; valid: {list(FAMILIES)}")
    report = with_progress("evaluating", lambda progress: evaluate_policy(cfg, progress=progress))
    write_json(Path(args.out) / "policy_eval.json", report)
    out.print(eval_table(report))
    console.print(f"wrote {Path(args.out) / 'policy_eval.json'}")
    return 0
