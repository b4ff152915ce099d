"""Stages of a run folder that are reused when rerun with the same config.

A stage has a name, a config (anything JSON-able), the stages it reads from and the paths it writes. Its
*key* hashes its config and the keys of the stages it depends on, so a changed config changes the key of
that stage and of every stage downstream of it. ``DIR/stages/<name>.json`` records each stage:

- ``status``: ``running`` while it works, ``done`` when it finished (written atomically after its last
  output);
- ``key``, ``config``, ``depends`` (name -> key), ``versions``, ``seconds`` (wall time), ``result`` (what the
  stage returned, JSON-able: the part of summary.json it contributes).

Rerunning a stage: ``done`` with the same key and its outputs in place -> its recorded result, nothing
runs; ``running`` with the
same key (a killed run) -> it runs again over its outputs, so a stage that resumes (collection, the
paired evaluation) continues where it stopped; any other key -> its outputs are removed first, then it
runs.
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlashield.io import write_json

__all__ = ["StageRunner", "code_fingerprint", "package_versions"]

VERSIONED = ("vla-shield", "torch", "numpy", "scipy", "scikit-learn", "mujoco", "metaworld", "ray")


def package_versions() -> dict[str, str]:
    """Python and the installed versions of the packages results depend on."""
    from importlib.metadata import PackageNotFoundError, version

    found = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = "not installed"
    return found


@functools.cache
def code_fingerprint() -> str:
    """A hash of the installed package's Python sources: results made by other code do not match."""
    root = Path(__file__).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _key(config: Any, depends: dict[str, str]) -> str:
    text = json.dumps({"config": config, "depends": depends}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class StageOutcome:
    result: Any
    reused: bool
    seconds: float


class StageRunner:
    """Runs the stages of one run folder in order (see the module doc)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.keys: dict[str, str] = {}
        self.records: dict[str, dict[str, Any]] = {}

    def record_path(self, name: str) -> Path:
        return self.root / "stages" / f"{name}.json"

    def _read(self, name: str) -> dict[str, Any] | None:
        path = self.record_path(name)
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: corrupt stage record ({err}); delete it to rerun the stage") from err

    def _write(self, name: str, record: dict[str, Any]) -> None:
        write_json(self.record_path(name), record)

    def _dep_keys(self, name: str, depends: Sequence[str]) -> dict[str, str]:
        missing = [d for d in depends if d not in self.keys]
        if missing:
            raise ValueError(f"stage {name!r} depends on {missing}, which have not run in this runner")
        return {d: self.keys[d] for d in depends}

    def is_done(
        self, name: str, config: Any, depends: Sequence[str] = (), outputs: Sequence[str | Path] = ()
    ) -> bool:
        """Whether :meth:`run` would reuse the stage's recorded result: done with this key, and every
        output still there."""
        previous = self._read(name)
        key = _key(config, self._dep_keys(name, depends))
        return (
            previous is not None
            and previous["key"] == key
            and previous["status"] == "done"
            and all(Path(p).exists() for p in outputs)
        )

    def run(
        self,
        name: str,
        config: Any,
        work: Callable[[], Any],
        depends: Sequence[str] = (),
        outputs: Sequence[str | Path] = (),
    ) -> StageOutcome:
        """``work()`` unless the stage is done with this key; ``outputs`` are removed when the key changed."""
        dep_keys = self._dep_keys(name, depends)
        key = _key(config, dep_keys)
        previous = self._read(name)
        if previous is not None and self.is_done(name, config, depends, outputs):
            self.keys[name] = key
            self.records[name] = previous | {"reused": True}
            return StageOutcome(previous["result"], True, previous["seconds"])
        self.keys[name] = key
        if previous is None or previous["key"] != key:
            for path in outputs:
                path = Path(path)
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        record = {
            "name": name,
            "status": "running",
            "key": key,
            "config": config,
            "depends": dep_keys,
            "versions": package_versions(),
        }
        self._write(name, record)
        started = time.time()
        result = work()
        record |= {"status": "done", "seconds": round(time.time() - started, 2), "result": result}
        self._write(name, record)
        self.records[name] = record | {"reused": False}
        return StageOutcome(result, False, record["seconds"])
