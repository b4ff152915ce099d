"""Helpers shared by the command modules: task lists, progress bars, the consoles."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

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


def env_tasks(value: str) -> tuple[str, ...]:
    """``--env`` spelling of a task set: ``metaworld`` (the five-task suite) or ``libero:SUITE[,SUITE]``."""
    from vlashield.envs.tasks import DEFAULT_TASKS

    name, _, suites = value.partition(":")
    if name == "metaworld" and not suites:
        return DEFAULT_TASKS
    if name == "libero" and suites:
        return task_list(suites)
    raise argparse.ArgumentTypeError(f"--env is metaworld or libero:SUITE[,SUITE], got {value!r}")


def add_pool_options(parser: argparse.ArgumentParser) -> None:
    """``--workers`` and ``--ray-address``: the shared worker pool (``rollout.pool.map_on_workers``)."""
    parser.add_argument(
        "--workers", type=int, default=2, help="worker processes (0: in this process, no Ray)"
    )
    parser.add_argument("--ray-address", help="a Ray cluster to run on (default: local workers)")


def add_task_options(parser: argparse.ArgumentParser, default: str) -> None:
    """``--tasks`` (names) or ``--env`` (a whole suite), both setting ``args.tasks``."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--tasks",
        type=task_list,
        help=f"comma-separated Meta-World names, LIBERO tasks (libero_spatial/3) or suites ({default})",
    )
    group.add_argument(
        "--env",
        dest="tasks",
        metavar="BENCHMARK",
        type=env_tasks,
        help="a whole benchmark instead: metaworld (the five-task suite) or libero:SUITE (its ten tasks)",
    )


LOG_EVERY_S = 30.0  # where the console is not a terminal: a plain progress line per task at most this often


class LoggedProgress(Progress):
    """rich's progress bar. Where its console is not a terminal (a log file, CI, ``nohup``) rich draws only
    the final state, so a long job would look stuck: there each task also prints a plain line at most every
    ``LOG_EVERY_S`` seconds while it runs, ``<description>: <done>/<total>, <elapsed> s[, ~<eta> s left]``;
    the estimate is the rate since the task's first count (a resumed job starts part way)."""

    def __init__(self, *columns: Any, **kwargs: Any):
        super().__init__(*columns, **kwargs)
        self._logged: dict[TaskID, tuple[float, str]] = {}  # task -> (elapsed s, description) last printed
        self._first: dict[TaskID, tuple[float, float]] = {}  # task -> (elapsed s, count) at its first update

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        if self.console.is_terminal:
            return
        task = next(t for t in self.tasks if t.id == task_id)
        elapsed = task.elapsed or 0.0
        since, first = self._first.setdefault(task_id, (elapsed, task.completed))
        if task.completed < first:  # a shared bar's next part counts from 0 again
            since, first = self._first[task_id] = (elapsed, task.completed)
        last, described = self._logged.get(task_id, (0.0, task.description))
        # a bar reused for several parts (one per candidate) says each new part at once; rich's own
        # `finished` stays set once a part completes, so the count is compared instead
        if task.total is not None and task.completed >= task.total and described == task.description:
            return
        if elapsed - last < LOG_EVERY_S and described == task.description:
            return
        self._logged[task_id] = (elapsed, task.description)
        done, total = int(task.completed), task.total
        rate = (done - first) / (elapsed - since) if elapsed > since else 0.0  # since the first count
        left = f", ~{(total - done) / rate:.0f} s left" if total and rate > 0 else ""
        of = f"/{total:.0f}" if total else ""
        self.console.print(f"{task.description}: {done}{of}, {elapsed:.0f} s{left}", highlight=False)


def progress_bar() -> Progress:
    return LoggedProgress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def with_progress(description: str, work: Callable[[Callable[..., None]], T]) -> T:
    """Run ``work(progress)`` under a progress bar that ``progress(done, total[, part])`` advances;
    ``part`` names what the count is of (a candidate, an arm) when one bar serves several."""
    with progress_bar() as bar:
        job = bar.add_task(description, total=None)

        def advance(done: int, total: int | None, part: str | None = None) -> None:
            named = description if part is None else f"{description}: {part}"
            bar.update(job, completed=done, total=total, description=named)

        return work(advance)


def command_group(
    commands: argparse._SubParsersAction, name: str, help: str, description: str | None
) -> argparse._SubParsersAction:
    """A command with subcommands of its own (``vla-shield NAME COMMAND``): its subparsers."""
    group = commands.add_parser(name, help=help, description=description)
    return group.add_subparsers(dest=f"{name}_command", required=True, metavar="COMMAND")
