"""``vla-shield collect`` and ``vla-shield dataset {info,split}``: the labelled activation dataset."""

from __future__ import annotations

import argparse
import json

from rich.table import Table

from vlashield.cli.common import add_pool_options, add_task_options, command_group, out, with_progress

PRESET_NAMES = (
    "smoke",
    "quick",
    "eval",
    "vision",
    "paper",
)  # rollout.collect.PRESETS (tested), not imported here


def add_parser(commands: argparse._SubParsersAction) -> None:
    col = commands.add_parser(
        "collect",
        help="run the frozen policy under the perturbation suite, capture sites, label, store",
        description="Collect labelled episodes with activations into DATA_DIR. Rerunning the same command "
        "resumes: finished episodes are kept, unfinished ones redone.",
    )
    source = col.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", help="a CollectConfig as YAML or JSON")
    source.add_argument("--preset", choices=PRESET_NAMES, help="a built-in collection size")
    col.add_argument("--out", required=True, help="dataset folder")
    col.add_argument("--policy", help="override the config's policy (pretrained, a folder, smolvla:PATH)")
    add_task_options(col, "default: the config's")
    add_pool_options(col)
    col.add_argument("--append", action="store_true", help="add to a dataset made with another config/policy")
    col.set_defaults(run=run_collect)

    sub = command_group(commands, "dataset", "inspect and split a collected dataset", __doc__)
    info = sub.add_parser(
        "info",
        help="episodes, steps, size, failure rates, label balance",
        description="Summarise a rollout dataset.",
    )
    info.add_argument("dir")
    info.add_argument("--json", action="store_true")
    info.add_argument("--verify", action="store_true", help="recompute every episode checksum")
    info.set_defaults(run=run_info)
    split = sub.add_parser(
        "split",
        help="train/val/test split by layout, stored in the dataset",
        description="Write DIR/splits.json: every layout (task, seed) in one split, stratified by task "
        "and outcome.",
    )
    split.add_argument("dir")
    split.add_argument("--fractions", default="0.7,0.15,0.15", help="train,val,test")
    split.add_argument("--seed", type=int, default=0)
    split.set_defaults(run=run_split)


def run_collect(args: argparse.Namespace) -> int:
    import dataclasses

    from vlashield.config import load_config
    from vlashield.rollout.collect import PRESETS, CollectConfig, collect

    cfg = load_config(CollectConfig, args.config) if args.config else PRESETS[args.preset]
    if args.policy:
        cfg = dataclasses.replace(cfg, policy=args.policy)
    if args.tasks:
        cfg = dataclasses.replace(cfg, tasks=args.tasks)
    rows = with_progress(
        "episodes",
        lambda progress: collect(
            cfg,
            args.out,
            workers=args.workers,
            ray_address=args.ray_address,
            append=args.append,
            progress=progress,
        ),
    )
    failures = sum(not r["success"] for r in rows)
    out.print(f"collected {len(rows)} episodes ({failures} failures) into {args.out}")
    return 0


def dataset_table(info: dict) -> Table:
    title = (
        f"{info['episodes']} episodes, {info['steps']} steps, {info['size_bytes'] / 1e6:.1f} MB, "
        f"{info['label_balance']['fraction_positive']:.1%} of steps y=1; failure types "
        + ", ".join(f"{k} {v}" for k, v in sorted(info["failure_types"].items()))
    )
    table = Table(title=title)
    for col in ("variant", "episodes", "failure rate"):
        table.add_column(col)
    for name, row in info["failure_rate_by_variant"].items():
        table.add_row(name, str(row["episodes"]), f"{row['failure_rate']:.2f}")
    return table


def run_info(args: argparse.Namespace) -> int:
    from vlashield.rollout.dataset import RolloutDataset

    info = RolloutDataset(args.dir, verify=args.verify).info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    out.print(dataset_table(info))
    return 0


def run_split(args: argparse.Namespace) -> int:
    from vlashield.rollout.dataset import RolloutDataset

    train, val, test = (float(f) for f in args.fractions.split(","))
    splits = RolloutDataset(args.dir).split((train, val, test), seed=args.seed)
    out.print(", ".join(f"{k}: {len(v)} episodes" for k, v in splits.items()))
    return 0
