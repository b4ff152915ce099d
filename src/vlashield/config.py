"""Dataclass configs <-> plain dicts, JSON and YAML, written atomically next to every artifact, and
artifacts (safetensors weights beside a JSON record).

Every config in vla-shield is a dataclass of plain fields (numbers, strings, tuples, nested dataclasses).
:func:`config_from_dict` refuses unknown keys by name, so a typo in a YAML file is an error, not a
silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from vlashield.io import atomic_write_bytes, atomic_write_text, write_json

__all__ = [
    "config_from_dict",
    "config_to_dict",
    "load_artifact",
    "load_config",
    "save_artifact",
    "save_config",
    "save_tensors",
]

T = TypeVar("T")


def config_to_dict(config: Any) -> dict[str, Any]:
    """A dataclass as a JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _coerce(tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return config_from_dict(tp, value)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return value if value is None or len(args) != 1 else _coerce(args[0], value)
    if origin is tuple and isinstance(value, list):
        items = typing.get_args(tp)
        item = items[0] if items else Any
        return tuple(_coerce(item, v) for v in value)
    return value


def config_from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys raise ``ValueError`` naming them."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; valid fields: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _coerce(hints[k], v) for k, v in data.items()})


def save_tensors(path: str | os.PathLike, tensors: dict[str, Any]) -> None:
    """Save named torch tensors as a safetensors file, atomically and with the usual permissions
    (safetensors' own ``save_file`` writes in place, owner-only)."""
    from safetensors.torch import save  # torch is heavy; only writers of weights need it

    atomic_write_bytes(path, save({k: v.contiguous() for k, v in tensors.items()}))


def save_config(config: Any, path: str | os.PathLike) -> None:
    """Save a dataclass config as JSON or YAML, chosen by the file suffix."""
    data = config_to_dict(config)
    if Path(path).suffix in (".yaml", ".yml"):
        atomic_write_text(path, yaml.safe_dump(data, sort_keys=False))
    else:
        write_json(path, data)


def load_config(cls: type[T], path: str | os.PathLike) -> T:
    """Load a dataclass config from a JSON or YAML file."""
    text = Path(path).read_text()
    data = yaml.safe_load(text) if Path(path).suffix in (".yaml", ".yml") else json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    return config_from_dict(cls, data)


def save_artifact(
    folder: str | os.PathLike, stem: str, tensors: dict[str, Any], meta: dict[str, Any]
) -> None:
    """``folder/stem.safetensors`` (named tensors) and ``folder/stem.json`` (``meta``), each atomic."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_tensors(folder / f"{stem}.safetensors", tensors)
    write_json(folder / f"{stem}.json", meta)


def load_artifact(folder: str | os.PathLike, stem: str, what: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The (tensors, meta) :func:`save_artifact` wrote, with errors naming a missing, corrupt or truncated
    file (``what`` names the artifact in them, e.g. "risk head"). Never unpickles anything."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    meta_path, weights_path = folder / f"{stem}.json", folder / f"{stem}.safetensors"
    for path in (meta_path, weights_path):
        if not path.exists():
            raise FileNotFoundError(f"{folder} holds no {what} ({path.name} missing)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path} is corrupt ({err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path} is corrupt (not a JSON object)")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{weights_path} is corrupt or truncated ({err})") from err
    return tensors, meta
