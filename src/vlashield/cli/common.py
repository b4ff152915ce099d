"""Helpers shared by the command modules: task lists, progress bars, JSON output."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from vlashield.config import atomic_write_text

console = Console(stderr=True)  # progress and messages
out = Console(width=None if sys.stdout.isatty() else 140)  # tables and results


def task_list(value: str) -> tuple[str, ...]:
    from vlashield.envs.tasks import get_task

    try:
        return tuple(get_task(t.strip()).name for t in value.split(",") if t.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def progress_bar() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")
