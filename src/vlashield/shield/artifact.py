"""The shield as one folder, and building one from a Phase 1/2 run.

``DIR/shield.json``           schema, version, :class:`ShieldConfig`, the policy's name and fingerprint
``DIR/risk_head.{json,safetensors}``       the risk head with its calibration map
``DIR/corrector/corrector.{json,safetensors}``, ``DIR/corrector/flow_<role>.{json,safetensors}``
                              the correction (only when the residual actuator is used)
``DIR/value_gate.{json,safetensors}``      the learned value gate (only with ``config.value_gate``)
``DIR/router.{json,safetensors}``, ``DIR/corrector.vision_upstream/...``
                              a routed shield's domain router and its vision-upstream correction (the
                              ``corrector/`` one is the action-expert domain's)
``DIR/view.{json,safetensors}``           the view rectifier's references (only with ``config.view``)
``DIR/*_fit.json``                         reports of how a part was fit (validation figures): read by
                              people, not loaded, and not part of the shield's id

Loading checks every part against the policy it is given and refuses another policy by name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

from vlashield.config import config_from_dict, config_to_dict
from vlashield.correction.corrector import Corrector
from vlashield.correction.online import ResidualCorrection
from vlashield.envs.perturbations import ACTION_EXPERT, VISION_UPSTREAM
from vlashield.io import atomic_write_bytes, write_json
from vlashield.policies.base import SitePolicy
from vlashield.rectification.view import ViewRectifier
from vlashield.risk.training import load_risk_head
from vlashield.shield.routing import DomainRouter
from vlashield.shield.shield import Shield, ShieldConfig
from vlashield.shield.value_gate import ValueGate, ValueGateConfig, fit_from_branches

__all__ = [
    "build_shield",
    "fit_value_shield",
    "load_shield",
    "route_shield",
    "save_shield",
    "shield_id",
    "with_value_gate",
    "with_view",
]

SCHEMA = "vlashield.shield"
CORRECTOR_DIRS = {
    ACTION_EXPERT: "corrector",
    VISION_UPSTREAM: "corrector.vision_upstream",
}  # domain -> folder


def _sites(policy: SitePolicy) -> dict[str, int]:
    return {name: spec.width for name, spec in policy.sites.items()}


def _correction(folder: Path, policy: SitePolicy, role: str) -> ResidualCorrection:
    """The correction (corrector and ``role``'s flow) saved in ``folder``, checked against ``policy``."""
    corrector = Corrector.from_pretrained(folder, policy.fingerprint(), _sites(policy))
    return ResidualCorrection(corrector, folder, role)


def build_shield(run: str | Path, policy: SitePolicy, config: ShieldConfig) -> Shield:
    """A shield from ``RUN`` (Phase 1's risk head; Phase 2's corrector and flows when the residual is
    used; the value gate when the config has one) for ``policy``, which must be the policy the run was
    made with."""
    run = Path(run)
    head = load_risk_head(run, policy.fingerprint())
    corrections = {}
    if config.actuators.uses("residual"):
        domains = CORRECTOR_DIRS if config.routed else {ACTION_EXPERT: CORRECTOR_DIRS[ACTION_EXPERT]}
        for domain, name in domains.items():
            corrections[domain] = _correction(run / name, policy, config.actuators.role)
    value_gate = ValueGate.from_pretrained(run) if config.value_gate else None
    router = DomainRouter.from_pretrained(run) if config.routed else None
    view = ViewRectifier.from_pretrained(run) if config.view else None
    return Shield(
        policy,
        head,
        config,
        corrections.get(ACTION_EXPERT),
        value_gate=value_gate,
        router=router,
        corrections=corrections if config.routed else None,
        view=view,
    )


def save_shield(shield: Shield, folder: str | Path, run: str | Path) -> None:
    """Write ``shield`` to ``folder``, copying its risk head from the run it was built from and each
    correction from the folder it was read from."""
    folder, run = Path(folder), Path(run)
    copies = {name: run / name for name in ("risk_head.json", "risk_head.safetensors")}
    for domain, correction in shield.corrections.items():
        if correction is not None:  # from the folder it was read from
            for name in (
                f"{stem}.{ext}"
                for stem in ("corrector", f"flow_{correction.role}")
                for ext in ("json", "safetensors")
            ):
                copies[f"{CORRECTOR_DIRS[domain]}/{name}"] = correction.folder / name
    for name, source in copies.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(folder / name, source.read_bytes())
    if shield.value_gate is not None:
        shield.value_gate.save_pretrained(folder)
    if shield.router is not None:
        shield.router.save_pretrained(folder)
    if shield.view is not None:
        shield.view.save_pretrained(folder)
    meta = {
        "schema": SCHEMA,
        "version": 1,
        "config": config_to_dict(shield.config),
        "policy": shield.policy.name,
        "policy_fingerprint": shield.policy.fingerprint(),
        "correction_site": None if shield.correction is None else shield.correction.site,
        "routes": shield.router.config.routes if shield.router is not None else None,
    }
    write_json(folder / "shield.json", meta)


def load_shield(folder: str | Path, policy: SitePolicy) -> Shield:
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


def with_value_gate(base: str | Path, value_gate: ValueGate, out: str | Path, policy: SitePolicy) -> Shield:
    """A copy of the shield folder ``base`` whose gate is ``value_gate`` (choosing among its actuators,
    with ``base``'s actuator settings), saved to ``out``; returns the new shield."""
    shield = load_shield(base, policy)
    actuators = dataclasses.replace(shield.config.actuators, actuators=tuple(value_gate.config.actuators))
    config = dataclasses.replace(shield.config, actuators=actuators, value_gate=True)
    if actuators.uses("residual") and shield.correction is None:
        raise ValueError(f"the value gate may engage the residual, but {base} has no corrector")
    return _save_copy(base, shield, config, out, value_gate=value_gate)


def route_shield(
    base: str | Path, router: DomainRouter, vision_run: str | Path, out: str | Path, policy: SitePolicy
) -> Shield:
    """A copy of the shield folder ``base`` (its residual the action-expert domain's correction) whose
    residual is routed by ``router``: vision-upstream entries write the correction of ``vision_run``
    (a Phase 2 run at the router's vision route, e.g. ``vision.out``, trained on the same risk head's
    z_t); saved to ``out``; returns the new shield."""
    base, vision_run, out = Path(base), Path(vision_run), Path(out)
    shield = load_shield(base, policy)
    if not shield.config.actuators.uses("residual"):
        raise ValueError(f"{base} has no residual to route")
    if (vision_run / "risk_head.safetensors").read_bytes() != (base / "risk_head.safetensors").read_bytes():
        raise ValueError(
            f"{vision_run}'s correction was trained on another risk head's z_t than {base}'s; train it on "
            "a copy of the shield's run"
        )
    corrections = {
        ACTION_EXPERT: shield.correction,
        VISION_UPSTREAM: _correction(vision_run / "corrector", policy, shield.config.actuators.role),
    }
    config = dataclasses.replace(shield.config, routed=True)
    return _save_copy(base, shield, config, out, router=router, corrections=corrections)


def with_view(base: str | Path, view: ViewRectifier, out: str | Path, policy: SitePolicy) -> Shield:
    """A copy of the shield folder ``base`` that also turns back cameras ``view`` finds turned, saved to
    ``out``; returns the new shield."""
    shield = load_shield(base, policy)
    return _save_copy(base, shield, dataclasses.replace(shield.config, view=True), out, view=view)


def _save_copy(
    base: str | Path, shield: Shield, config: ShieldConfig, out: str | Path, **parts: Any
) -> Shield:
    """``shield`` (loaded from ``base``) rebuilt with ``config`` and its own parts (correction, value
    gate, router and per-domain corrections, view rectifier) except those ``parts`` replace; saved to
    ``out`` and returned."""
    own: dict[str, Any] = {
        "correction": shield.corrections[ACTION_EXPERT],
        "value_gate": shield.value_gate,
        "router": shield.router,
        "corrections": shield.corrections if shield.config.routed else None,
        "view": shield.view,
    }
    copy = Shield(shield.policy, shield.head, config, **(own | parts))
    Path(out).mkdir(parents=True, exist_ok=True)
    save_shield(copy, out, base)
    return copy


def shield_id(shield_dir: Path) -> str:
    """A content hash of a shield folder (every file's path and bytes but the ``*_fit.json`` reports,
    which are not loaded): equal ids, equal shields."""
    digest = hashlib.sha256()
    for path in sorted(p for p in shield_dir.rglob("*") if p.is_file() and not p.name.endswith("_fit.json")):
        digest.update(path.relative_to(shield_dir).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def fit_value_shield(
    fit_rows: list[dict[str, Any]],
    val_rows: list[dict[str, Any]],
    budget: int,
    shield_dir: str | Path,
    out: str | Path,
    policy: SitePolicy,
    config: ValueGateConfig,
) -> tuple[ValueGate, dict[str, Any]]:
    """The shield folder ``shield_dir`` gated by a value gate fit on the branch rows ``fit_rows`` and
    chosen on ``val_rows`` (all made with that shield and remedy ``budget``: ``branch_sets``), saved to
    ``out``; returns the gate and its validation figures (also ``OUT/value_gate_fit.json``)."""
    gate, figures = fit_from_branches(fit_rows, val_rows, dataclasses.replace(config, budget=budget))
    with_value_gate(shield_dir, gate, out, policy)
    write_json(Path(out) / "value_gate_fit.json", figures)
    return gate, figures
