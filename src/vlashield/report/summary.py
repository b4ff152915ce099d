"""``DIR/summary.json``: every headline figure of a demo run in one documented file (docs/report.md,
validated against ``summary.schema.json``, shipped with the package).

Built from the stored artifacts alone: the stage records (``DIR/stages/*.json``), Phase 1/2's
``phase1/metrics.json``, the branch summaries (``branches/<split>/branch_summary.json``),
``tuning/tuning.json``, and each arm's ``closed_loop/<arm>/closed_loop.json`` with its shield folder's
``shield.json`` (which gate, which correction sites).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

from vlashield.io import json_ready, write_json
from vlashield.layout import ARMS, BRANCHES, STAGES, TUNING

__all__ = ["PHASE1_KEYS", "build_summary", "load_schema", "validate_summary", "write_summary"]

SCHEMA_VERSION = 1
PHASE1_KEYS = (
    "wauc",
    "ap",
    "ttf_pearson",
    "silhouette",
    "ece_before",
    "ece_after",
    "ece_before_prefailure",
    "ece_after_prefailure",
    "brier_before",
    "brier_after",
    "temperature",
    "safe_mlp",
    "safe_lstm",
    "safe_auc",
    "auc_time_matched",
    "auc_prefailure",
    "median_lead_steps",
    "gate_chosen_on_val",
)
FLOW_KEYS = ("val_loss", "residual_norm", "nonzero_frac")


def load_schema() -> dict[str, Any]:
    return json.loads(resources.files("vlashield.report").joinpath("summary.schema.json").read_text())


def validate_summary(summary: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming the first place where ``summary`` breaks the schema."""
    import jsonschema

    try:
        jsonschema.validate(summary, load_schema())
    except jsonschema.ValidationError as err:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise ValueError(f"summary.json does not match its schema at {where}: {err.message}") from err


def _json(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise ValueError(f"{path} is missing: run `vla-shield demo` (or the stage that writes it) first")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: corrupt JSON ({err})") from err


def _flows(metrics: dict[str, Any]) -> dict[str, Any]:
    rescue = metrics.get("rescue", {})
    out = {}
    for role, flow in metrics.get("flows", {}).items():
        row = {k: flow.get(k) for k in FLOW_KEYS}
        result = rescue.get(role, {})
        row["rescue_rate"] = result.get("rescue", {}).get("rate")
        row["harm_rate"] = result.get("harm", {}).get("rate")
        row["rescue_ci95"] = result.get("rescue", {}).get("ci95")
        row["harm_ci95"] = result.get("harm", {}).get("ci95")
        out[role] = row
    return out


def shield_kind(shield_dir: Path) -> dict[str, Any]:
    """What gate decides and where the residual writes, from a shield folder's ``shield.json``:
    ``gate`` (learned value / always on / hysteresis, with the Table 5 mechanisms switched on, e.g.
    ``hysteresis+task-conditioned``), ``actuators`` and ``sites`` (the correction sites; a routed
    shield's per domain); a view-rectifying shield's gate ends in ``, view-rectified``."""
    meta = _json(shield_dir / "shield.json")
    cfg, gate = meta["config"], meta["config"]["gate"]
    if cfg.get("value_gate"):
        kind = "learned value"
    elif gate["always_on"]:
        kind = "always on"
    else:
        mechanisms = {
            "nominal-aware": gate["nominal_floor"] > 0,
            "persistence": gate["persistence"] > 1,
            "budget": gate["budget"] > 0,
            "cooldown": gate["cooldown"] > 0,
            "action gate": gate["min_action_change"] > 0 or gate["min_candidate_change"] > 0,
            "task-conditioned": bool(gate["task_delta_high"]),
            "stall exit": gate["stall_steps"] > 0,
        }
        kind = "+".join(["hysteresis", *(m for m, on in mechanisms.items() if on)])
    routes = meta.get("routes")
    sites = list(routes.values()) if routes else [s for s in [meta.get("correction_site")] if s]
    if routes:
        kind += ", domain-routed"
    if cfg.get("view"):
        kind += ", view-rectified"
    return {"gate": kind, "actuators": list(cfg["actuators"]["actuators"]), "sites": sites}


def _branches(run: Path, result: dict[str, Any]) -> dict[str, Any] | None:
    """The value of each actuator on the train and val branches, and the value gate's fit (or None)."""
    if not result:
        return None
    values = {}
    for split in ("train", "val"):
        summary = _json(run / BRANCHES / split / "branch_summary.json")
        values[split] = {
            arm: {k: v["all"][k] for k in ("n", "value", "value_ci95", "rescues", "harms")}
            for arm, v in summary["arms"].items()
        }
    return {"values": values, "value_gate": result}


def build_summary(run: str | Path) -> dict[str, Any]:
    """summary.json's content for the demo folder ``run`` (module doc)."""
    run = Path(run)
    records = {name: _json(run / "stages" / f"{name}.json") for name in STAGES}
    unfinished = [n for n, r in records.items() if r["status"] != "done"]
    if unfinished:
        raise ValueError(f"{run}: stages {unfinished} have not finished; rerun `vla-shield demo`")
    metrics = _json(run / "phase1" / "metrics.json")
    tuning = _json(run / TUNING / "tuning.json")
    demo_cfg = _json(run / "demo.config.json")
    arms = {}
    for arm in sorted(p.name for p in (run / "closed_loop").iterdir() if (p / "closed_loop.json").exists()):
        report = _json(run / "closed_loop" / arm / "closed_loop.json")
        arms[arm] = shield_kind(run / ARMS[arm]) | {
            "candidate": tuning["chosen"] if arm == "chosen" else arm,
            "shield_id": report["shield"],
            "first_seed": report["config"]["seed"],
            "pairs_per_cell": report["config"]["episodes"],
            "rows": report["rows"],
        }
    check = _json(run / "env_check.json")
    summary = {
        "schema_version": SCHEMA_VERSION,
        "versions": records["report"]["versions"],
        "policy": {"spec": demo_cfg["collect"]["policy"], "fingerprint": metrics.get("policy_fingerprint")},
        "seeds": {
            "check": demo_cfg["check"]["seed"],
            "collect": demo_cfg["collect"]["seed"],
            "tune": demo_cfg["tune"]["seed"],
            "evaluate": demo_cfg["evaluate"]["seed"],
        },
        "stages": {
            name: {"key": r["key"], "seconds": r["seconds"], "versions": r["versions"]}
            for name, r in records.items()
        },
        "check": {"renderer": check["renderer"], "steps_per_s": check["steps_per_s"]},
        "dataset": records["collect"]["result"]["splits"],
        "phase1": {k: metrics.get(k) for k in PHASE1_KEYS},
        "injection_site": metrics.get("injection_site", {}).get("site"),
        "flows": _flows(metrics),
        "tuning": {
            "rule": tuning["rule"],
            "chosen": tuning["chosen"],
            "chosen_level": tuning.get("chosen_level", "val"),
            "candidates": tuning["candidates"],
        },
        "ablation": _json(run / "ablation" / "table3.json")
        if records["ablation"]["result"]["runs"]
        else None,
        "branches": _branches(run, records["branch"]["result"]),
        "closed_loop": arms,
        "videos": records["report"]["result"].get("videos", []),
    }
    return json_ready(summary)


def write_summary(run: str | Path, wall_seconds: float | None = None) -> dict[str, Any]:
    """Build, validate and atomically write ``RUN/summary.json``; ``wall_seconds`` of the demo call."""
    summary = build_summary(run)
    if wall_seconds is not None:
        summary["wall_seconds"] = round(wall_seconds, 1)
    else:
        previous = Path(run) / "summary.json"
        if previous.exists():
            summary["wall_seconds"] = json.loads(previous.read_text()).get("wall_seconds")
    validate_summary(summary)
    write_json(Path(run) / "summary.json", summary)
    return summary
