"""The shield as one folder, and building one from a Phase 1/2 run.

``DIR/shield.json``           schema, version, :class:`ShieldConfig`, the policy's name and fingerprint
``DIR/risk_head.{json,safetensors}``       the risk head with its calibration map
``DIR/corrector/corrector.{json,safetensors}``, ``DIR/corrector/flow_<role>.{json,safetensors}``
                              the correction (only when the residual actuator is used)
``DIR/value_gate.{json,safetensors}``      the learned value gate (only with ``config.value_gate``)

Loading checks every part against the policy it is given and refuses another policy by name.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from vlashield.config import atomic_write_bytes, atomic_write_text, config_from_dict, config_to_dict
from vlashield.correction.corrector import Corrector
from vlashield.correction.online import ResidualCorrection
from vlashield.risk.training import load_risk_head
from vlashield.shield.shield import Shield, ShieldConfig
from vlashield.shield.value_gate import ValueGate

__all__ = ["build_shield", "load_shield", "save_shield", "with_value_gate"]

SCHEMA = "vlashield.shield"


def _sites(policy: Any) -> dict[str, int]:
    return {name: spec.width for name, spec in policy.sites.items()}


def build_shield(run: str | Path, policy: Any, config: ShieldConfig) -> Shield:
    """A shield from ``RUN`` (Phase 1's risk head; Phase 2's corrector and flows when the residual is
    used; the value gate when the config has one) for ``policy``, which must be the policy the run was
    made with."""
    run = Path(run)
    fingerprint = policy.fingerprint()
    head = load_risk_head(run, fingerprint)
    correction = None
    if config.actuators.uses("residual"):
        corrector = Corrector.from_pretrained(run / "corrector", fingerprint, _sites(policy))
        correction = ResidualCorrection(corrector, run / "corrector", config.actuators.role)
    value_gate = ValueGate.from_pretrained(run) if config.value_gate else None
    return Shield(policy, head, config, correction, value_gate=value_gate)


def save_shield(shield: Shield, folder: str | Path, run: str | Path) -> None:
    """Write ``shield`` to ``folder``, copying its parts from the run it was built from."""
    folder, run = Path(folder), Path(run)
    files = ["risk_head.json", "risk_head.safetensors"]
    if shield.correction is not None:
        role = shield.correction.role
        files += [
            f"corrector/{stem}.{ext}"
            for stem in ("corrector", f"flow_{role}")
            for ext in ("json", "safetensors")
        ]
    for name in files:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(folder / name, (run / name).read_bytes())
    if shield.value_gate is not None:
        shield.value_gate.save_pretrained(folder)
    meta = {
        "schema": SCHEMA,
        "version": 1,
        "config": config_to_dict(shield.config),
        "policy": shield.policy.name,
        "policy_fingerprint": shield.policy.fingerprint(),
        "correction_site": None if shield.correction is None else shield.correction.site,
    }
    atomic_write_text(folder / "shield.json", json.dumps(meta, indent=2) + "\n")


def load_shield(folder: str | Path, policy: Any) -> Shield:
    """The shield saved in ``folder``, wrapped around ``policy`` (refused unless it is the policy the
    shield was made for)."""
    folder = Path(folder)
    path = folder / "shield.json"
    if not path.exists():
        raise FileNotFoundError(f"{folder} is not a shield folder (shield.json missing)")
    try:
        meta = json.loads(path.read_text())
        if meta.get("schema") != SCHEMA:
            raise ValueError(f"schema {meta.get('schema')!r} is not {SCHEMA!r}")
        config = config_from_dict(ShieldConfig, meta["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is corrupt or not a shield ({err})") from err
    if meta["policy_fingerprint"] != policy.fingerprint():
        raise ValueError(
            f"{folder} is a shield for policy {meta.get('policy')} {meta['policy_fingerprint']}, not for "
            f"this policy ({policy.name} {policy.fingerprint()})"
        )
    return build_shield(folder, policy, config)


def with_value_gate(base: str | Path, value_gate: ValueGate, out: str | Path, policy: Any) -> Shield:
    """A copy of the shield folder ``base`` whose gate is ``value_gate`` (choosing among its actuators,
    with ``base``'s actuator settings), saved to ``out``; returns the new shield."""
    shield = load_shield(base, policy)
    actuators = dataclasses.replace(shield.config.actuators, actuators=tuple(value_gate.config.actuators))
    config = dataclasses.replace(shield.config, actuators=actuators, value_gate=True)
    correction = shield.correction
    if actuators.uses("residual") and correction is None:
        raise ValueError(f"the value gate may engage the residual, but {base} has no corrector")
    gated = Shield(policy, shield.head, config, correction, value_gate=value_gate)
    Path(out).mkdir(parents=True, exist_ok=True)
    save_shield(gated, out, base)
    return gated
