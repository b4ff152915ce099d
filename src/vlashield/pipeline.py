"""The main job, ``vla-shield demo``: every stage of the shield pipeline on the embedded benchmark, each
reused when rerun with the same config (:mod:`vlashield.stages`).

The stages, their order and the folders they write are :mod:`vlashield.layout`'s; here each is one row
of :data:`PIPELINE` (name, title, the config its key hashes, the stages it reads, the paths it writes)
and one small function that does its work on a :class:`Run` (the run folder, its config and what the
stages share: the collection and the policy, loaded once). :func:`run_pipeline` walks the table.

Presets (:data:`PRESETS`): ``smoke`` (minutes, the test suite runs it end to end), ``quick`` (``make
demo``) and ``full`` (the benchmark sizes of benchmarks/closed_loop.py).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol

from vlashield import layout, seeds
from vlashield.config import config_to_dict
from vlashield.correction.rescue import RescueConfig
from vlashield.correction.training import FlowConfig
from vlashield.evaluation.branches import BranchConfig
from vlashield.evaluation.closed_loop import ClosedLoopConfig
from vlashield.evaluation.tuning import CANDIDATES
from vlashield.io import write_json
from vlashield.policies.base import SitePolicy
from vlashield.rectification.view import ViewConfig
from vlashield.risk.training import RiskTrainConfig
from vlashield.rollout.check import CheckConfig
from vlashield.rollout.collect import PRESETS as COLLECT_PRESETS
from vlashield.rollout.collect import CollectConfig
from vlashield.rollout.dataset import RolloutDataset
from vlashield.shield.value_gate import ValueGateConfig
from vlashield.stages import StageRunner

__all__ = ["PIPELINE", "PRESETS", "DemoConfig", "Run", "SilentUI", "Stage", "StageUI", "run_pipeline"]


@dataclass
class DemoConfig:
    """Sizes of every stage. Closed-loop seeds: tuning and evaluation blocks of :mod:`vlashield.seeds`."""

    check: CheckConfig = field(default_factory=CheckConfig)
    collect: CollectConfig = field(default_factory=lambda: copy.deepcopy(COLLECT_PRESETS["quick"]))
    split: tuple[float, float, float] = (0.7, 0.15, 0.15)
    phase1: RiskTrainConfig = field(default_factory=RiskTrainConfig)
    intervals_resamples: int = 1000  # bootstrap resamples of Phase 1's intervals
    flow: FlowConfig = field(default_factory=FlowConfig)
    potent_per_task: int = 1  # held-out episodes per task whose Jacobians give the potent split
    rescue: RescueConfig = field(default_factory=RescueConfig)
    # branches per split (train: the value models, val: their C, threshold and floor); value_gate None:
    # no branch stage and no value candidate
    branch: BranchConfig = field(default_factory=lambda: BranchConfig(states=2, max_episodes=30))
    value_gate: ValueGateConfig | None = field(default_factory=ValueGateConfig)
    # view rectification added to the paper-faithful shield as one more candidate; None: no such candidate
    view: ViewConfig | None = field(default_factory=ViewConfig)
    candidates: tuple[str, ...] = CANDIDATES
    tune: ClosedLoopConfig = field(
        default_factory=lambda: ClosedLoopConfig(episodes=1, seed=seeds.TUNE.first)
    )
    evaluate: ClosedLoopConfig = field(
        default_factory=lambda: ClosedLoopConfig(episodes=2, seed=seeds.EVALUATE.first)
    )
    ablation: bool = True  # Runs A-D (Table 3): four more risk heads
    videos: int = 4  # paired videos in the report (0: none)


SMOKE_TASKS = ("push", "pick-place")  # the two the shipped policy fails most

PRESETS: dict[str, DemoConfig] = {
    # every stage in minutes on two tasks: the test suite runs it end to end
    "smoke": DemoConfig(
        check=CheckConfig(tasks=SMOKE_TASKS, episodes=1, speed_steps=30),
        collect=CollectConfig(
            tasks=SMOKE_TASKS,
            variants={
                "nominal": 3,
                "action_noise/continuous": 2,
                "image_blur/continuous": 2,
                "joint_noise/continuous": 2,
            },
            seed=seeds.COLLECT_SMOKE.first,
        ),
        split=(0.4, 0.3, 0.3),
        phase1=RiskTrainConfig(max_epochs=2),
        intervals_resamples=50,
        flow=FlowConfig(hidden=32, layers=1, max_epochs=2),
        rescue=RescueConfig(budget=10, max_failed=2, max_successful=2),
        branch=BranchConfig(actuators=("residual", "handover"), states=1, budget=10, max_episodes=1),
        value_gate=ValueGateConfig(actuators=("residual",)),
        candidates=("paper", "handover"),  # and the value gate
        # tuning on the perturbed family only (the rule then has no nominal check: tested elsewhere)
        tune=ClosedLoopConfig(
            tasks=SMOKE_TASKS, families=("action_noise",), episodes=1, seed=seeds.TUNE.first
        ),
        evaluate=ClosedLoopConfig(tasks=SMOKE_TASKS, families=("nominal", "action_noise"), episodes=1),
        videos=0,
    ),
    # ``make demo``, sized for <= 25 minutes with the install on two cores: Runs A-D off (five more heads:
    # --preset full or ablate-risk), early stopping after 3 epochs without a better checkpoint (5 in the
    # benchmark), at most 10 successful restore points in the rescue test, the candidates the benchmark's
    # tuning left standing (docs/shield.md; resample@task: the task-conditioned gate) and the value gate
    "quick": DemoConfig(
        check=CheckConfig(episodes=4, speed_steps=100),
        phase1=RiskTrainConfig(threads=2, patience=3),  # nothing else runs while a head trains
        intervals_resamples=500,
        ablation=False,
        rescue=RescueConfig(max_successful=10),
        branch=BranchConfig(states=2, max_episodes=6),
        candidates=("paper", "resample", "handover", "resample@fpr0.05", "resample@task"),
    ),
    # the benchmark's sizes (benchmarks/closed_loop.py, benchmarks/value_gate.py): hours on two cores
    "full": DemoConfig(
        collect=copy.deepcopy(COLLECT_PRESETS["eval"]),
        phase1=RiskTrainConfig(threads=2),
        split=(0.45, 0.2, 0.35),
        tune=ClosedLoopConfig(episodes=3, seed=seeds.TUNE.first),
        evaluate=ClosedLoopConfig(episodes=20),
        videos=8,
    ),
}


Progress = Callable[..., None]  # progress(done, total[, part]): part names the candidate or arm


class StageUI(Protocol):
    """How the pipeline talks: ``stage(i, n, title, path, reused)`` as each stage starts,
    ``progress(description, work)`` runs ``work(progress)``."""

    def stage(self, index: int, total: int, title: str, path: Path, reused: bool) -> None: ...

    def progress(self, description: str, work: Callable[[Progress], Any]) -> Any: ...


class SilentUI:
    """The default :class:`StageUI`: says nothing."""

    def stage(self, index: int, total: int, title: str, path: Path, reused: bool) -> None:
        pass

    def progress(self, description: str, work: Callable[[Progress], Any]) -> Any:
        return work(lambda done, total, part=None: None)


@dataclass
class Run:
    """One run folder being made: its config, where it lives, how it talks, and what its stages share."""

    cfg: DemoConfig
    out: Path
    workers: int
    ui: StageUI

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    @cached_property
    def dataset(self) -> RolloutDataset:
        """The collection (after the collect stage), refused when too small for Phase 1."""
        from vlashield.risk.phase1 import too_small_for_phase1

        dataset = RolloutDataset(self.path(layout.DATASET))
        reason = too_small_for_phase1(dataset)
        if reason is not None:
            raise ValueError(f"the collection is too small for Phase 1: {reason}; collect more episodes")
        return dataset

    @cached_property
    def policy(self) -> SitePolicy:
        from vlashield.policies.factory import load_policy

        return load_policy(self.cfg.collect.policy)

    def progress(self, description: str, work: Callable[[Progress], Any]) -> Any:
        return self.ui.progress(description, work)


def _check(run: Run) -> Any:
    from vlashield.rollout.check import run_check

    result = run.progress("benchmark check", lambda p: run_check(run.cfg.check, p))
    write_json(run.path(layout.CHECK), result)
    return result


def _collect(run: Run) -> Any:
    from vlashield.rollout.collect import collect

    data_dir = run.path(layout.DATASET)
    run.progress("episodes", lambda p: collect(run.cfg.collect, data_dir, workers=run.workers, progress=p))
    dataset = RolloutDataset(data_dir, verify=True)
    splits = dataset.split(run.cfg.split)
    return {"info": dataset.info(), "splits": {k: len(v) for k, v in splits.items()}}


def _phase1(run: Run) -> Any:
    from vlashield.risk.phase1 import run_phase1

    cfg, phase1_dir = run.cfg, run.path(layout.PHASE1)
    run.progress(
        "risk head epochs",
        lambda p: run_phase1(
            run.dataset, phase1_dir, cfg.phase1, epoch_progress=p, n_resamples=cfg.intervals_resamples
        ),
    )
    return {"summary": (phase1_dir / "summary.md").read_text()}


def _ablation(run: Run) -> Any:
    from vlashield.risk.phase1 import run_ablation

    if not run.cfg.ablation:
        return {"runs": []}
    return {"runs": list(run_ablation(run.dataset, run.path(layout.ABLATION), run.cfg.phase1))}


def _phase2(run: Run) -> Any:
    """Phase 2 into Phase 1's folder, then the paper-faithful shield of Phase 1/2 (its settings from val),
    which the branch and view stages start from."""
    from vlashield.correction.phase2 import run_fit_subspace, run_potent, run_train_flow
    from vlashield.correction.rescue import run_rescue
    from vlashield.evaluation.tuning import candidate_configs
    from vlashield.shield.artifact import build_shield, save_shield

    cfg, dataset, policy, phase1_dir = run.cfg, run.dataset, run.policy, run.path(layout.PHASE1)
    run_fit_subspace(dataset, phase1_dir)
    run_train_flow(dataset, phase1_dir, cfg.flow)
    run.progress(
        "potent split episodes",
        lambda p: run_potent(dataset, phase1_dir, policy, per_task=cfg.potent_per_task, progress=p),
    )
    run.progress(
        "rescue-test restore points", lambda p: run_rescue(dataset, phase1_dir, policy, cfg.rescue, p)
    )
    paper = candidate_configs(phase1_dir, dataset, ("paper",))["paper"]
    save_shield(build_shield(phase1_dir, policy, paper), run.path(layout.PAPER), phase1_dir)
    return {}


def _branch(run: Run) -> Any:
    from vlashield.evaluation.branches import branch_sets, run_branches
    from vlashield.shield.artifact import fit_value_shield

    cfg, branch_dir, paper = run.cfg, run.path(layout.BRANCHES), run.path(layout.PAPER)
    if cfg.value_gate is None:
        return {}
    for split in ("train", "val"):

        def branch(p: Progress, split: str = split) -> Any:
            config = dataclasses.replace(cfg.branch, split=split)
            data = run.path(layout.DATASET)
            return run_branches(data, paper, config, branch_dir / split, workers=run.workers, progress=p)

        run.progress(f"{split} branch points", branch)
    (fit, val), budget = branch_sets([branch_dir / "train", branch_dir / "val"], paper)
    gate, figures = fit_value_shield(
        fit, val, budget, paper, branch_dir / "value" / "shield", run.policy, cfg.value_gate
    )
    return {"val": figures["val"], "threshold": gate.threshold, "min_p": gate.config.min_p}


def _view_tasks(cfg: DemoConfig) -> tuple[str, ...]:
    """The tasks the view rectifier needs references for: every closed-loop task."""
    return tuple(dict.fromkeys([*cfg.tune.tasks, *cfg.evaluate.tasks]))


def _view(run: Run) -> Any:
    from vlashield.rectification.view import fit_view
    from vlashield.shield.artifact import with_view

    if run.cfg.view is None:
        return {}
    view = fit_view(run.policy, _view_tasks(run.cfg), run.cfg.view)
    with_view(run.path(layout.PAPER), view, run.path(layout.VIEW, "shield"), run.policy)
    return {}


def _extra_candidates(run: Run) -> dict[str, str | Path]:
    """The shields tuning evaluates as they are: the value-gated and the view-rectifying one, where the
    config makes them."""
    folders = {
        "value": run.path(layout.BRANCHES, "value", "shield"),
        layout.VIEW_CANDIDATE: run.path(layout.VIEW, "shield"),
    }
    return {name: folders[name] for name in _extra_names(run.cfg)}


def _extra_names(cfg: DemoConfig) -> list[str]:
    return (["value"] if cfg.value_gate is not None else []) + ([layout.VIEW_CANDIDATE] if cfg.view else [])


def _tune(run: Run) -> Any:
    from vlashield.evaluation.tuning import tune_shield

    return run.progress(
        "tuning pairs (per candidate)",
        lambda p: tune_shield(
            run.path(layout.PHASE1),
            run.dataset,
            run.policy,
            run.cfg.tune,
            run.path(layout.TUNING),
            names=run.cfg.candidates,
            extra=_extra_candidates(run),
            workers=run.workers,
            progress=lambda name, done, n: p(done, n, name),
        ),
    )


def _evaluate(run: Run) -> Any:
    from vlashield.evaluation.closed_loop import evaluate_shield
    from vlashield.shield.artifact import shield_id

    closed_loop = run.path(layout.CLOSED_LOOP)
    reports: dict[str, Any] = {}
    evaluated: dict[str, str] = {}  # shield id -> the arm that evaluated it
    for arm, folder in layout.ARMS.items():
        if not run.path(folder).exists():  # no value gate or view candidate in this config
            continue
        sid = shield_id(run.path(folder))
        same = evaluated.get(sid)
        if same is not None:  # the same shield (tuning chose the paper-faithful one): same pairs
            shutil.copytree(closed_loop / same, closed_loop / arm, dirs_exist_ok=True)
            reports[arm] = reports[same]
            continue
        evaluated[sid] = arm

        def pairs(p: Progress, folder: str = folder, arm: str = arm) -> Any:
            return evaluate_shield(
                run.path(folder),
                run.cfg.evaluate,
                closed_loop / arm,
                workers=run.workers,
                base_cache=closed_loop / "base_pairs.jsonl",
                progress=p,
            )

        reports[arm] = run.progress(f"{arm} shield pairs", pairs)["shield"]
    return {"shields": reports}


def _report(run: Run) -> Any:
    if not run.cfg.videos:
        shutil.rmtree(run.path("videos"), ignore_errors=True)
        return {"videos": []}
    from vlashield.report.videos import film_pairs

    return {
        "videos": run.progress("paired videos", lambda p: film_pairs(run.out, run.cfg.videos, progress=p))
    }


@dataclass(frozen=True)
class Stage:
    """One row of the pipeline: ``work(run)`` returns the stage's result (its part of summary.json);
    ``config(cfg)`` is what its key hashes, ``outputs(run)`` the paths it writes (removed when its key
    changed), ``shows`` the path the terminal names for it."""

    name: str
    title: str
    work: Callable[[Run], Any]
    config: Callable[[DemoConfig], Any]
    outputs: Callable[[Run], list[Path]]
    shows: str
    depends: tuple[str, ...] = ()


PIPELINE: tuple[Stage, ...] = (
    Stage(
        "check",
        "benchmark check",
        _check,
        lambda cfg: config_to_dict(cfg.check),
        lambda run: [run.path(layout.CHECK)],
        layout.CHECK,
    ),
    Stage(
        "collect",
        "collection",
        _collect,
        lambda cfg: {"collect": config_to_dict(cfg.collect), "split": list(cfg.split)},
        lambda run: [run.path(layout.DATASET)],
        layout.DATASET,
    ),
    Stage(
        "phase1",
        "Phase 1 (probes, risk head, calibration, gate, baselines)",
        _phase1,
        lambda cfg: {"train": config_to_dict(cfg.phase1), "intervals_resamples": cfg.intervals_resamples},
        lambda run: [run.path(layout.PHASE1)],
        layout.PHASE1,
        ("collect",),
    ),
    Stage(
        "ablation",
        "Runs A-D (Table 3)",
        _ablation,
        lambda cfg: {"train": config_to_dict(cfg.phase1), "on": cfg.ablation},
        lambda run: [run.path(layout.ABLATION)] if run.cfg.ablation else [],  # off: nothing to keep
        layout.ABLATION,
        ("collect",),
    ),
    Stage(
        "phase2",
        "Phase 2 (subspace, conceptors, residual flows, potent split, rescue test)",
        _phase2,
        lambda cfg: {
            "flow": config_to_dict(cfg.flow),
            "potent_per_task": cfg.potent_per_task,
            "rescue": config_to_dict(cfg.rescue),
        },
        lambda run: [run.path(layout.PHASE1, "corrector"), run.path(layout.PAPER)],
        f"{layout.PHASE1}/corrector",
        ("phase1",),
    ),
    Stage(
        "branch",
        "counterfactual branches and the learned value gate",
        _branch,
        lambda cfg: {"branch": config_to_dict(cfg.branch), "value_gate": config_to_dict(cfg.value_gate)},
        lambda run: [run.path(layout.BRANCHES)] if run.cfg.value_gate is not None else [],
        layout.BRANCHES,
        ("phase2",),
    ),
    Stage(
        "view",
        "view rectifier (nominal references) on the paper-faithful shield",
        _view,
        lambda cfg: (
            None if cfg.view is None else {"view": config_to_dict(cfg.view), "tasks": _view_tasks(cfg)}
        ),
        lambda run: [run.path(layout.VIEW)] if run.cfg.view is not None else [],
        layout.VIEW,
        ("phase2",),
    ),
    Stage(
        "tune",
        "shield tuning on tuning seeds",
        _tune,
        lambda cfg: {
            "closed_loop": config_to_dict(cfg.tune),
            "candidates": [*cfg.candidates, *_extra_names(cfg)],
        },
        lambda run: [run.path(layout.TUNING)],
        layout.TUNING,
        ("branch", "view"),
    ),
    Stage(
        "evaluate",
        "paired closed-loop evaluation on held-out seeds",
        _evaluate,
        lambda cfg: {"closed_loop": config_to_dict(cfg.evaluate)},
        lambda run: [run.path(layout.CLOSED_LOOP)],
        layout.CLOSED_LOOP,
        ("tune",),
    ),
    Stage(
        "report",
        "report (summary.json, figures, report.html, videos)",
        _report,
        lambda cfg: {"videos": cfg.videos},
        lambda run: [run.path("videos")] if run.cfg.videos else [],
        "report.html",
        ("evaluate", "check"),
    ),
)
assert tuple(s.name for s in PIPELINE) == layout.STAGES, "PIPELINE and layout.STAGES name the same stages"


def run_pipeline(
    cfg: DemoConfig, out: str | Path, *, workers: int = 2, ui: StageUI | None = None
) -> dict[str, Any]:
    """Run (or reuse) every stage of :data:`PIPELINE` into ``out`` (one Ray runtime for all their pools),
    then write summary.json and report.html; returns summary.json's content."""
    from vlashield.report import build_report, write_summary
    from vlashield.rollout.pool import ray_session

    for loop in (cfg.tune, cfg.evaluate):
        if loop.policy != cfg.collect.policy:
            raise ValueError(
                f"the closed-loop policy {loop.policy!r} is not the collected {cfg.collect.policy!r}"
            )
    started, run = time.time(), Run(cfg, Path(out), workers, ui or SilentUI())
    write_json(run.path("demo.config.json"), config_to_dict(cfg))
    runner = StageRunner(run.out)
    with ray_session():
        for index, stage in enumerate(PIPELINE, 1):
            config, outputs = stage.config(cfg), stage.outputs(run)
            reused = runner.is_done(stage.name, config, stage.depends, outputs)
            run.ui.stage(index, len(PIPELINE), stage.title, run.path(stage.shows), reused)
            runner.run(stage.name, config, functools.partial(stage.work, run), stage.depends, outputs)
    summary = write_summary(run.out, wall_seconds=time.time() - started)
    build_report(run.out)
    return summary
