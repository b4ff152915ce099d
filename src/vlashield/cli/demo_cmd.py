"""``vla-shield demo`` (the main job: every stage of :mod:`vlashield.pipeline`, reused when rerun) and
``vla-shield report`` (summary.json and report.html rebuilt from a finished demo folder)."""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

from vlashield.cli.common import console, out, with_progress

PRESET_NAMES = ("smoke", "quick", "full")  # vlashield.pipeline.PRESETS (imported only to run)


def add_parser(commands: argparse._SubParsersAction) -> None:
    demo = commands.add_parser(
        "demo",
        help="run the whole shield pipeline on the embedded benchmark (stages reused when rerun)",
        description="Every stage on the embedded benchmark: benchmark check, collection, Phase 1, Runs "
        "A-D, Phase 2 (subspace, conceptors, flows, potent split, rescue test), shield tuning on tuning "
        "seeds, the paired closed-loop evaluation on held-out seeds, and the report (summary.json, "
        "report.html, paired videos). A stage whose config is unchanged is reused; a changed one reruns "
        "with everything after it. Presets: smoke (minutes), quick (make demo), full (benchmark sizes).",
    )
    demo.add_argument("--preset", default="quick", choices=PRESET_NAMES, help="stage sizes (default quick)")
    demo.add_argument("--out", default="runs/demo", help="run folder (default: runs/demo)")
    demo.add_argument("--workers", type=int, default=2, help="worker processes (0: in this process)")
    demo.add_argument("--videos", type=int, help="paired videos in the report (default: the preset's)")
    demo.set_defaults(run=run_demo)

    report = commands.add_parser(
        "report",
        help="rebuild summary.json and report.html of a finished demo folder from its stored artifacts",
        description="Rebuild DIR/summary.json (validated against its schema) and the self-contained "
        "DIR/report.html from the artifacts a finished `vla-shield demo` left in DIR; nothing is re-run.",
    )
    report.add_argument("dir", help="a demo run folder")
    report.set_defaults(run=run_report)


class _Console:
    """The pipeline's reporter on the terminal: stage headers and progress bars; ``reused`` keeps which
    stages were reused, by title."""

    def __init__(self) -> None:
        self.reused: dict[str, bool] = {}

    def stage(self, index, total, title, path, reused):
        self.reused[title] = reused
        note = " (reused: same config)" if reused else ""
        console.print(f"[bold]Stage {index}/{total}: {title}[/bold] -> {path}{note}")

    def progress(self, description, work):
        return with_progress(description, work)


def run_demo(args: argparse.Namespace) -> int:
    from vlashield.evaluation.closed_loop import closed_loop_markdown
    from vlashield.pipeline import PRESETS, run_pipeline

    cfg = copy.deepcopy(PRESETS[args.preset])
    if args.videos is not None:
        cfg.videos = args.videos
    started, ui = time.time(), _Console()
    summary = run_pipeline(cfg, args.out, workers=args.workers, ui=ui)
    for arm, a in summary["closed_loop"].items():
        rows = [r for r in a["rows"] if r["task"] == "all"]
        out.print(closed_loop_markdown(rows, f"Closed loop, {arm} shield ({a['candidate']}), held-out seeds"))
    out.print(stage_times(summary["stages"], ui.reused))
    out.print(f"demo finished in {time.time() - started:.0f} s; report: {Path(args.out) / 'report.html'}")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from vlashield.report import build_report, write_summary

    write_summary(args.dir)
    out.print(f"wrote {build_report(args.dir)}")
    return 0


def stage_times(stages: dict[str, dict], reused: dict[str, bool]) -> str:
    """A markdown table of the stages' wall times (summary.json's ``stages``; a reused stage shows the
    seconds of the run that made it)."""
    from vlashield.pipeline import PIPELINE

    lines = ["Stage wall times", "", "| stage | seconds | this run |", "|---|---:|---|"]
    for stage in PIPELINE:
        if stage.name in stages:
            made = "reused" if reused.get(stage.title) else "ran"
            lines.append(f"| {stage.name} | {stages[stage.name]['seconds']:.0f} | {made} |")
    total = sum(stages[s.name]["seconds"] for s in PIPELINE if s.name in stages)
    return "\n".join([*lines, f"| all | {total:.0f} | |"])
