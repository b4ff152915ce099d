"""``vla-shield demos {record,info}``: scripted-expert demonstrations for behaviour cloning."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rich.table import Table

from vlashield.cli.common import add_task_options, command_group, out, progress_bar


def add_parser(commands: argparse._SubParsersAction) -> None:
    sub = command_group(commands, "demos", "scripted-expert demonstrations", __doc__)

    record = sub.add_parser(
        "record",
        help="record expert episodes (images, state, actions, instruction) to a dataset",
        description="Record successful scripted-expert episodes into DIR (zarr steps + Parquet episodes). "
        "Rerunning the same command resumes where it stopped.",
    )
    record.add_argument("--out", required=True, help="dataset folder")
    add_task_options(record, "default: the five-task suite; LIBERO: its bowl tasks")
    record.add_argument("--episodes", type=int, default=50, help="successful demos per task")
    record.add_argument("--seed", type=int, default=0, help="first seed")
    record.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="std of noise on executed actions; labels stay the clean expert action",
    )
    record.add_argument("--image-size", type=int, default=96, help="square image size, pixels")
    record.add_argument(
        "--cameras", default="corner", help="comma-separated cameras (LIBERO: agentview,robot0_eye_in_hand)"
    )
    record.add_argument("--append", action="store_true", help="add to a dataset written with another config")
    record.set_defaults(run=run_record)

    info = sub.add_parser("info", help="summarise a demonstration dataset", description="Summarise DIR.")
    info.add_argument("dir", help="dataset folder")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.add_argument("--out", help="also write the summary, the recording's config and the code version")
    info.set_defaults(run=run_info)


def run_record(args: argparse.Namespace) -> int:
    from vlashield.envs.metaworld_env import EnvConfig
    from vlashield.training.demos import RecordConfig, record_demos

    env = EnvConfig(image_size=args.image_size, cameras=tuple(c for c in args.cameras.split(",") if c))
    cfg = RecordConfig(
        episodes_per_task=args.episodes, seed=args.seed, action_noise=args.action_noise, env=env
    )
    if args.tasks:
        cfg.tasks = args.tasks
    with progress_bar() as bar:
        # each task's clock starts at its first attempt, so its time left counts its own demos only
        jobs = {t: bar.add_task(t, total=cfg.episodes_per_task, start=False) for t in cfg.tasks}
        started: set[str] = set()

        def progress(task: str, kept: int, wanted: int) -> None:
            if task not in started:
                started.add(task)
                bar.start_task(jobs[task])
            bar.update(jobs[task], completed=kept)

        store = record_demos(cfg, args.out, allow_config_change=args.append, progress=progress)
    out.print(f"{sum(r['kept'] for r in store.episodes)} demos, {store.total_steps} steps in {args.out}")
    return 0


def summarise(path: str) -> dict:
    """Per task: attempts, kept demonstrations, their steps, the expert's success rate over attempts and,
    on LIBERO, the layouts (init states) the kept ones start from."""
    import pyarrow.parquet as pq

    from vlashield.envs.tasks import is_libero
    from vlashield.seeds import layout_of

    rows = pq.read_table(f"{path}/episodes.parquet").to_pylist()
    summary: dict = {}
    for row in rows:
        s = summary.setdefault(row["task"], {"attempts": 0, "kept": 0, "steps": 0, "successes": 0})
        s["attempts"] += 1
        s["kept"] += int(row["kept"])
        s["successes"] += int(row["success"])
        s["steps"] += row["stop"] - row["start"]
    for task, s in summary.items():
        s["expert_success_rate"] = s.pop("successes") / s["attempts"]
        if is_libero(task):  # LIBERO's 50 init states per task
            kept = {row["seed"] for row in rows if row["task"] == task and row["kept"]}
            s["layouts"] = sorted({layout_of(seed, 50) for seed in kept})
    return summary


def run_info(args: argparse.Namespace) -> int:
    summary = summarise(args.dir)
    if args.out:
        from vlashield.io import code_version, write_json

        config = json.loads((Path(args.dir) / "store.json").read_text())["config"]
        write_json(args.out, {"config": config, "per_task": summary, "code": code_version()})
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    table = Table(title=f"Demonstrations in {args.dir}")
    for col in ("task", "attempts", "kept", "steps"):
        table.add_column(col, justify="right" if col != "task" else "left")
    for task, s in summary.items():
        table.add_row(task, str(s["attempts"]), str(s["kept"]), str(s["steps"]))
    out.print(table)
    return 0
