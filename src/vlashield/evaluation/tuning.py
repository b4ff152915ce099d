"""Choosing the shield without peeking: candidate shields evaluated closed loop on tuning seeds.

A candidate is a remedy at a gate *level*, named ``remedy`` at the level Phase 1 chose and
``remedy@level`` otherwise. Levels are gate settings (delta_high, delta_low, K) chosen on validation
traces (``RUN/gate_sweep_val.json``), each the best episode TPR (then longest lead) under its limit:

=============  ============================================================================================
``val``        Phase 1's operating point (``gate_chosen_on_val``: episode FPR's Wilson bound <= 0.1)
``fpr0.02``    val per-step FPR <= 0.02 (earlier, more frequent entries)
``fpr0.05``    val per-step FPR <= 0.05 (the false-trigger budget of the paper's Tables 6-7)
``task``       task-conditioned (Table 5): level ``val``'s setting with its own entry threshold per task,
               the best episode TPR among that task's val traces at per-step FPR <= 0.05 (delta_low and K
               kept; a task with none under the limit keeps the global one)
=============  ============================================================================================

A level whose setting equals an earlier level's is dropped. Remedies:

==========================  ===========================================================================
``paper``                   the paper-faithful configuration, at level ``val`` only: residual at the
                            injection site, hysteresis, and the Table 5 mechanisms with fixed settings
                            (nominal-aware floor = the 0.9 quantile of the max risk of nominal successful
                            val episodes, persistence 2, budget 20, cooldown 10, stall exit after 10
                            steps); always reported
``residual``                the residual alone, hysteresis only
``replan``                  re-query the policy every step while active
``resample``                risk-verified best of 4 chunks while active
``residual+resample``       both
``retry``                   back off to the last low-risk state and try again (budget 2)
``handover``                the diagnostic ceiling at that level (the scripted expert from the first
                            trigger); never chosen; left out when a task has no scripted expert
                            (LIBERO beyond its bowl tasks)
==========================  ===========================================================================

Besides these, ``extra`` candidates are shield folders made elsewhere and evaluated as they are, under
their own name: ``value`` in the demo (``fit-value-gate``'s learned value gate, fit on branches of the
training and validation splits), or any ``NAME=DIR`` given to ``tune-shield --extra``.

Rule (recorded in ``tuning.json``): among the candidates other than handover whose nominal Delta SR is
>= -0.02 (when nominal pairs are evaluated), the highest mean Delta SR over the perturbed families; ties
go to fewer policy calls per step. Candidates share the base arms (``base_pairs.jsonl``).
"""

from __future__ import annotations

import copy
import functools
import itertools
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_to_dict
from vlashield.evaluation.closed_loop import ClosedLoopConfig, closed_loop_markdown, evaluate_shield
from vlashield.io import atomic_write_text, write_json
from vlashield.policies.base import SitePolicy
from vlashield.shield.actuators import ActuatorConfig
from vlashield.shield.artifact import shield_id
from vlashield.shield.gate import ShieldGateConfig, nominal_floor
from vlashield.shield.shield import ShieldConfig

__all__ = ["CANDIDATES", "candidate_configs", "candidate_names", "choose", "gate_levels", "tune_shield"]

REMEDIES = ("residual", "replan", "resample", "residual+resample", "retry", "handover")
TASK_FPR = 0.05  # the task-conditioned level's per-step FPR limit on val
LEVELS: dict[str, float | None] = {
    "val": None,
    "fpr0.02": 0.02,
    "fpr0.05": 0.05,
    "task": TASK_FPR,
}  # val FPR limit
NOMINAL_TOLERANCE = 0.02


def candidate_names(remedies: tuple[str, ...] = REMEDIES, levels: tuple[str, ...] = tuple(LEVELS)):
    """``paper`` and every remedy at every level, in the module doc's naming."""
    return ("paper", *(r if lv == "val" else f"{r}@{lv}" for lv in levels for r in remedies))


CANDIDATES = candidate_names()


def split_name(name: str) -> tuple[str, str]:
    """``"resample@fpr0.05"`` -> ``("resample", "fpr0.05")``; no level means ``val``."""
    remedy, _, level = name.partition("@")
    return remedy, level or "val"


def gate_levels(run: str | Path) -> dict[str, ShieldGateConfig]:
    """level -> the hysteresis setting of the module doc's table, distinct settings only."""
    from vlashield.io import read_metrics
    from vlashield.risk.gate import best_at_fpr

    run = Path(run)
    chosen = read_metrics(run, "gate_chosen_on_val", "vla-shield sweep-gate")
    setting = chosen["val"]
    if setting is None:
        raise ValueError(
            f"{run}: Phase 1 chose no gate setting on val (episode FPR <= {chosen.get('max_episode_fpr')} "
            f"by the {chosen.get('fpr_rule')}, with failures to detect): val needs both successes and "
            "failures of the policy, and a setting whose false alarms fit the limit. Collect more episodes "
            "or give val a larger share (`vla-shield dataset split DATA --fractions TRAIN,VAL,TEST`), rerun "
            "`vla-shield phase1`, then tune again"
        )
    sweep = run / "gate_sweep_val.json"
    rows = json.loads(sweep.read_text()) if sweep.exists() else []
    levels, seen = {}, set()
    for level, limit in LEVELS.items():
        if level == "task":  # built from level val's setting with the data (task_thresholds)
            continue
        row = setting if limit is None else best_at_fpr(rows, limit, per_step=True)
        if row is None:
            continue
        key = (row["delta_high"], row["delta_low"], row["exit_steps"])
        if key not in seen:
            seen.add(key)
            levels[level] = ShieldGateConfig(*key)
    return levels


def _val_risk(dataset: Any, run: Path) -> tuple[Any, np.ndarray]:
    """The val split and the run's calibrated p on it."""
    from vlashield.risk.data import load_split
    from vlashield.risk.training import load_risk_head, predict

    val = load_split(dataset, "val")
    return val, predict(load_risk_head(run), val)["p"]


def task_thresholds(dataset: Any, run: Path, base: ShieldGateConfig, max_fpr: float) -> dict[str, float]:
    """task -> entry threshold: per task, the val sweep of delta_high at ``base``'s delta_low and K, the
    best episode TPR at per-step FPR <= ``max_fpr`` (tasks with none under it are left out)."""
    from vlashield.risk.gate import best_at_fpr, sweep_gate

    val, p = _val_risk(dataset, run)
    failed, t_f = val.episode_outcomes()
    slices = val.episode_slices()
    thresholds = {}
    for task in sorted({e["task"] for e in val.episodes}):
        mine = [i for i, e in enumerate(val.episodes) if e["task"] == task]
        steps = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in mine])
        bounds = np.cumsum([0] + [slices[i].stop - slices[i].start for i in mine])
        rows = sweep_gate(
            p[steps],
            val.y[steps],
            [slice(a, b) for a, b in itertools.pairwise(bounds)],
            failed[mine],
            t_f[mine],
            delta_low=(base.delta_low,),
            exit_steps=(base.exit_steps,),
        )
        row = best_at_fpr(rows, max_fpr, per_step=True)
        if row is not None:
            thresholds[task] = float(row["delta_high"])
    return thresholds


def _val_nominal_floor(dataset: Any, run: Path) -> float:
    val, p = _val_risk(dataset, run)
    peaks = [
        float(p[sl].max())
        for e, sl in zip(val.episodes, val.episode_slices())
        if e["family"] == "nominal" and e["success"]
    ]
    return nominal_floor(peaks, 0.9) if peaks else 0.0


def candidate_configs(run: str | Path, dataset: Any, names: tuple[str, ...] = CANDIDATES) -> dict:
    """name -> ShieldConfig for the named candidates whose level exists for this run (module doc)."""
    run = Path(run)
    levels = gate_levels(run)
    for name in names:
        remedy, level = split_name(name)
        if name != "paper" and (remedy not in REMEDIES or level not in LEVELS):
            raise ValueError(f"unknown candidate {name!r}; valid: {CANDIDATES}")
    if any(split_name(n)[1] == "task" for n in names) and "val" in levels:
        task = copy.deepcopy(levels["val"])
        task.task_delta_high = task_thresholds(dataset, run, task, TASK_FPR)
        levels["task"] = task
    configs = {}
    for name in names:
        remedy, level = split_name(name)
        if level not in levels:  # the same setting as an earlier level, or none under its limit
            continue
        g = copy.deepcopy(levels[level])
        if name == "paper":
            g.nominal_floor = _val_nominal_floor(dataset, run)
            g.persistence, g.budget, g.cooldown, g.stall_steps = 2, 20, 10, 10
            remedy = "residual"
        configs[name] = ShieldConfig(g, ActuatorConfig(actuators=tuple(remedy.split("+"))))
    return configs


def choose(summaries: dict[str, dict[str, Any]]) -> str:
    """The rule of the module doc over ``summaries[name]`` = {perturbed_delta, nominal_delta, calls}."""
    eligible = {
        n: s
        for n, s in summaries.items()
        if split_name(n)[0] != "handover"
        and (s["nominal_delta"] is None or s["nominal_delta"] >= -NOMINAL_TOLERANCE)
    }
    if not eligible:
        raise ValueError("no candidate keeps nominal success within the tolerance")
    return max(eligible, key=lambda n: (eligible[n]["perturbed_delta"], -eligible[n]["calls"]))


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean Delta SR over perturbed families, nominal Delta SR, calls per step, from the family rows."""
    family = [r for r in rows if r["task"] == "all"]
    perturbed = [r["delta_sr"] for r in family if r["perturbation"] != "nominal"]
    nominal = [r["delta_sr"] for r in family if r["perturbation"] == "nominal"]
    n = sum(r["n"] for r in family)
    return {
        "perturbed_delta": float(np.mean(perturbed)) if perturbed else float("nan"),
        "nominal_delta": nominal[0] if nominal else None,
        "calls": sum(r["policy_calls_per_step"] * r["n"] for r in family) / max(n, 1),
        "fpr": float(np.mean(fprs)) if (fprs := [r["fpr"] for r in family if r["fpr"] is not None]) else None,
    }


def tune_shield(
    run: str | Path,
    dataset: Any,
    policy: SitePolicy,
    cfg: ClosedLoopConfig,
    out: str | Path,
    *,
    names: tuple[str, ...] = CANDIDATES,
    extra: Mapping[str, str | Path] | None = None,
    workers: int = 2,
    ray_address: str | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate every candidate on ``cfg``'s (tuning) seeds; write ``OUT/tuning.json``, ``tuning.md`` and
    the chosen shield as ``OUT/shield`` (the paper-faithful one stays in ``OUT/candidates/paper/shield``).
    ``extra``: name -> a shield folder for ``policy``, copied to ``OUT/candidates/<name>/shield``."""
    from vlashield.policies.scripted import has_scripted_expert
    from vlashield.shield.artifact import build_shield, load_shield, save_shield

    run, out, extra = Path(run), Path(out), dict(extra or {})
    configs = candidate_configs(run, dataset, names)
    if not all(has_scripted_expert(task) for task in cfg.tasks):  # no expert to hand over to (LIBERO)
        configs = {n: c for n, c in configs.items() if split_name(n)[0] != "handover"}
    clash = sorted(set(extra) & (set(configs) | {"paper"}))
    if clash:
        raise ValueError(f"extra candidates {clash} take the names of built-in ones")
    shields = {n: (lambda c=c: build_shield(run, policy, c)) for n, c in configs.items()}
    shields |= {n: (lambda d=d: load_shield(d, policy)) for n, d in extra.items()}  # another policy: refused
    sources = dict.fromkeys(configs, run) | {n: Path(d) for n, d in extra.items()}
    summaries, tables = {}, []
    for name, make in shields.items():
        folder = out / "candidates" / name
        save_shield(make(), folder / "shield", sources[name])
        report = evaluate_shield(
            folder / "shield",
            cfg,
            folder,
            workers=workers,
            ray_address=ray_address,
            base_cache=out / "base_pairs.jsonl",
            progress=None if progress is None else functools.partial(progress, name),
        )
        summaries[name] = summarise(report["rows"])
        tables.append(
            closed_loop_markdown([r for r in report["rows"] if r["task"] == "all"], f"Candidate {name}")
        )
    chosen = choose(summaries)
    save_shield(shields[chosen](), out / "shield", sources[chosen])
    task_gates = [c.gate for n, c in configs.items() if split_name(n)[1] == "task"]
    task_level = {"task": config_to_dict(task_gates[0])} if task_gates else {}
    result = {
        "rule": "max mean Delta SR over perturbed families, nominal Delta SR >= -0.02, handover excluded; "
        "ties: fewer policy calls per step",
        "seeds": {"first": cfg.seed, "pairs_per_cell": cfg.episodes},
        "levels": {lv: config_to_dict(g) for lv, g in gate_levels(run).items()} | task_level,
        "candidates": summaries,
        "extra": {n: shield_id(Path(d)) for n, d in extra.items()},  # the shields evaluated as they are
        "chosen": chosen,
        "chosen_level": split_name(chosen)[1],
    }
    write_json(out / "tuning.json", result)
    atomic_write_text(out / "tuning.md", f"Chosen on tuning seeds: **{chosen}**\n\n" + "\n".join(tables))
    return result
