"""Helpers shared by the command modules: task lists, progress bars, JSON output."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from vlashield.config import atomic_write_text

T = TypeVar("T")

console = Console(stderr=True)  # progress and messages
out = Console(width=None if sys.stdout.isatty() else 140)  # tables and results


def task_list(value: str) -> tuple[str, ...]:
    """Comma-separated Meta-World tasks, LIBERO tasks (``libero_spatial/3``) or whole LIBERO suites."""
    from vlashield.envs.tasks import expand_tasks

    try:
        return expand_tasks([t.strip() for t in value.split(",") if t.strip()])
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


def with_progress(description: str, work: Callable[[Callable[[int, int], None]], T]) -> T:
    """Run ``work(progress)`` under a progress bar that ``progress(done, total)`` advances."""
    with progress_bar() as bar:
        job = bar.add_task(description, total=None)
        return work(lambda done, total: bar.update(job, completed=done, total=total))


def write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")
