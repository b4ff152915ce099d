"""``load_policy(spec)``: the one place a policy is built from its name, for every command and worker.

Specs: ``"pretrained"`` (the TinyVLA shipped with vla-shield, Meta-World), ``"smolvla-libero"`` (the
SmolVLA shipped with vla-shield, behaviour-cloned here on LIBERO's bowl tasks: docs/lerobot.md; needs
``vla-shield[lerobot]``), ``"tinyvla:PATH"`` or a bare ``PATH`` (a TinyVLA folder saved by
``save_pretrained``), ``"smolvla:PATH"`` (a LeRobot SmolVLA checkpoint folder or hub id with its
processors; needs ``vla-shield[lerobot]``, runs on CUDA when there is one). A shipped policy is refused on
another simulator's tasks (its declared action space). Configs store
the spec string, so a worker process builds the same policy from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["POLICY_KINDS", "load_policy"]

POLICY_KINDS = ("tinyvla", "smolvla")


def load_policy(spec: str | Path = "pretrained") -> Any:
    """The policy named by ``spec`` (module doc), with its weights frozen."""
    from vlashield.policies.tinyvla import PRETRAINED_DIR, TinyVLAPolicy

    spec = str(spec)
    if spec == "pretrained":
        return TinyVLAPolicy.from_pretrained(PRETRAINED_DIR)
    if spec == "smolvla-libero":
        from vlashield.policies.smolvla import PRETRAINED_LIBERO, SmolVLAAdapter

        return SmolVLAAdapter.from_pretrained(PRETRAINED_LIBERO)
    kind, sep, path = spec.partition(":")
    if sep and kind == "smolvla":
        from vlashield.policies.smolvla import SmolVLAAdapter

        return SmolVLAAdapter.from_pretrained(path)
    if sep and kind in POLICY_KINDS:
        return TinyVLAPolicy.from_pretrained(path)
    if sep and len(kind) > 1 and not Path(spec).exists():
        raise ValueError(f"unknown policy kind {kind!r} in {spec!r}; valid: {', '.join(POLICY_KINDS)}")
    return TinyVLAPolicy.from_pretrained(spec)
