"""Files on disk, written so that a killed run loses nothing: atomic writes, JSON and JSON lines, and a
run folder's metrics store (``RUN/metrics.json``).

Every writer goes through a temporary file and an atomic rename (a reader sees the old file or the new
one, never half of one); JSON-lines files are appended row by row with an fsync, and a torn last line
(the row a killed writer was writing) is dropped on reading.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ResumableRows",
    "append_jsonl",
    "atomic_write_bytes",
    "atomic_write_text",
    "code_version",
    "json_ready",
    "read_json",
    "read_jsonl",
    "read_metrics",
    "update_metrics",
    "wall_times",
    "write_json",
    "write_jsonl",
]

_UMASK = os.umask(0)  # read once, at import (single-threaded), and put back at once
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename.

    The file gets the usual permissions (0666 less the umask), not mkstemp's owner-only 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, data: Any, indent: int | None = 2) -> None:
    """``data`` as JSON (``indent`` spaces, a final newline), atomically."""
    atomic_write_text(path, json.dumps(data, indent=indent) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """The JSON in ``path``; a corrupt file is a ``ValueError`` naming it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is corrupt ({err})") from err


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as Python numbers and lists, NaN / inf as None (JSON has
    no NaN), tuples as lists and mapping keys as strings, recursively."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, np.floating | float):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a JSON-lines file (none when it does not exist); a torn last line is dropped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def write_jsonl(path: str | os.PathLike, rows: list[dict[str, Any]]) -> None:
    """``rows`` as a JSON-lines file, atomically (e.g. to drop a torn last line before appending)."""
    atomic_write_text(path, "".join(json.dumps(row) + "\n" for row in rows))


def append_jsonl(path: str | os.PathLike, row: dict[str, Any]) -> None:
    """Append one row and fsync, so a kill loses at most the row being written."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


class ResumableRows:
    """The rows a killed run resumes from, each identified by the values of its ``key`` fields.

    ``PATH.jsonl``: one JSON line per row, appended and fsync'd (a torn last line is dropped from the file
    on opening). ``PATH.json``: ``{"config": made_with, "rows": [...]}``, rewritten atomically after each
    row, and read back only where its config equals ``made_with`` (another config starts afresh).
    """

    def __init__(self, path: str | os.PathLike, key: tuple[str, ...], made_with: Any = None):
        self.path, self.key, self.made_with = Path(path), key, json_ready(made_with)
        if self.path.suffix == ".jsonl":
            self.rows = read_jsonl(self.path)
            if self.path.exists():
                write_jsonl(self.path, self.rows)
        else:
            saved = read_json(self.path) if self.path.exists() else {}
            self.rows = saved.get("rows", []) if saved.get("config") == self.made_with else []
        self.done = {self.key_of(row) for row in self.rows}

    def key_of(self, row: dict[str, Any]) -> tuple:
        return tuple(row[k] for k in self.key)

    def __contains__(self, key: tuple) -> bool:
        return key in self.done

    def append(self, row: dict[str, Any]) -> None:
        """Keep ``row``, on disk before this returns."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rows.append(row)
        self.done.add(self.key_of(row))
        if self.path.suffix == ".jsonl":
            append_jsonl(self.path, row)
        else:
            write_json(self.path, {"config": self.made_with, "rows": self.rows}, indent=1)


def update_metrics(run: str | os.PathLike, updates: dict[str, Any]) -> dict[str, Any]:
    """Merge ``updates`` (made :func:`json_ready`) into ``RUN/metrics.json``, atomically; returns the
    merged dict."""
    path = Path(run) / "metrics.json"
    metrics = read_json(path) if path.exists() else {}
    metrics.update(json_ready(updates))
    write_json(path, metrics)
    return metrics


def read_metrics(run: str | os.PathLike, key: str, made_by: str) -> Any:
    """``RUN/metrics.json[key]``, or an error saying which command (``made_by``) writes it."""
    path = Path(run) / "metrics.json"
    metrics = read_json(path) if path.exists() else {}
    if key not in metrics:
        raise ValueError(f"{path} has no {key!r} yet: run `{made_by}` on this run folder first")
    return metrics[key]


def wall_times(result: str | os.PathLike, seconds: float, fresh: bool) -> dict[str, Any]:
    """The wall-time fields of a benchmark's result file ``result``: ``wall_s``, this call's seconds;
    ``resumed``, whether the call found earlier work to go on from or only summarised it (``not fresh``);
    ``wall_s_first_complete``, the seconds of the first call that did the whole job from nothing, kept
    from the file already there (a resumed call does not overwrite it; None until such a call ran)."""
    path = Path(result)
    first = read_json(path).get("wall_s_first_complete") if path.exists() else None
    if first is None and fresh:
        first = round(seconds, 1)
    return {"wall_s": round(seconds, 1), "resumed": not fresh, "wall_s_first_complete": first}


def code_version() -> dict[str, Any]:
    """The code a result was measured with: ``commit`` (git HEAD of the source checkout the package runs
    from; None for an installed wheel or outside git) and ``dirty`` (uncommitted changes under ``src/`` or
    ``benchmarks/``, the stored results in ``benchmarks/results/`` aside), and the package version."""
    import subprocess

    from vlashield import __version__

    here = Path(__file__).resolve()
    root = here.parents[2]
    if here != root / "src" / "vlashield" / "io.py":  # an installed copy: not the checkout's code
        return {"version": __version__, "commit": None, "dirty": None}

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    # stored results are not code: a benchmark writing its JSON must not mark the next one dirty
    changed = git("status", "--porcelain", "--", "src", "benchmarks", ":(exclude)benchmarks/results")
    dirty = None if commit is None else bool(changed)
    return {"version": __version__, "commit": commit, "dirty": dirty}
