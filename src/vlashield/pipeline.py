"""The main job, ``vla-shield demo``: every stage of the shield pipeline on the embedded benchmark, each
reused when rerun with the same config (:mod:`vlashield.stages`).

=============  ===============================================================  ==========================
stage          what it does                                                      writes (in DIR)
=============  ===============================================================  ==========================
``check``      renderer, speed, scripted-expert success per family               env_check.json
``collect``    labelled, perturbed episodes with activations; split by layout   dataset/
``phase1``     probes, risk head, calibration, gate sweep, SAFE baselines       phase1/ (summary.md)
``ablation``   the paper's Runs A-D and C with the step input (Table 3)         ablation/table3.json
``phase2``     subspace, conceptors, residual flows, potent split, rescue test  phase1/corrector/, flows
``branch``     counterfactual branches of train and val episodes (the paper     branches/ (value/shield)
               shield's actuators); a learned value gate fit on them
``tune``       candidate shields (the value gate and the paper-faithful one     tuning/ (tuning.json)
               with view rectification among them) paired against the base
               policy, tuning seeds
``evaluate``   chosen, paper-faithful, value-gated and view-rectifying shield,  closed_loop/<arm>/
               held-out seeds
``report``     summary.json, figures, report.html, paired videos                summary.json, report.html
=============  ===============================================================  ==========================

The policy check of earlier versions is gone: the closed-loop base arm measures the same thing. Presets
(:data:`PRESETS`): ``smoke`` (minutes, the test suite runs it end to end), ``quick`` (``make demo``) and
``full`` (the benchmark sizes of benchmarks/closed_loop.py).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlashield.config import atomic_write_text, config_to_dict
from vlashield.correction.rescue import RescueConfig
from vlashield.correction.training import FlowConfig
from vlashield.correction.view import ViewConfig
from vlashield.evaluation.branches import BranchConfig
from vlashield.evaluation.closed_loop import EVAL_SEED, TUNE_SEED, ClosedLoopConfig
from vlashield.evaluation.tuning import CANDIDATES
from vlashield.risk.training import RiskTrainConfig
from vlashield.rollout.check import CheckConfig
from vlashield.rollout.collect import PRESETS as COLLECT_PRESETS
from vlashield.rollout.collect import CollectConfig
from vlashield.shield.value_gate import ValueGateConfig
from vlashield.stages import StageRunner

__all__ = ["ARMS", "BRANCHES", "PRESETS", "TUNING", "DemoConfig", "run_pipeline"]

TUNING = "tuning"  # tune-shield's folder in DIR: the chosen shield in shield/, every candidate in candidates/
BRANCHES = "branches"  # the branch stage's folder: shield/ (branched with), train/, val/, value/shield
VIEW = "paper+view"  # the tuning candidate: the paper-faithful shield with view rectification
ARMS = {  # arm -> shield folder evaluated on held-out seeds (value, view: when the demo makes them)
    "chosen": f"{TUNING}/shield",
    "paper": f"{TUNING}/candidates/paper/shield",
    "value": f"{TUNING}/candidates/value/shield",
    "view": f"{TUNING}/candidates/{VIEW}/shield",
}


@dataclass
class DemoConfig:
    """Sizes of every stage. Closed-loop seeds: tuning ``TUNE_SEED``+, evaluation ``EVAL_SEED``+."""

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
    tune: ClosedLoopConfig = field(default_factory=lambda: ClosedLoopConfig(episodes=1, seed=TUNE_SEED))
    evaluate: ClosedLoopConfig = field(default_factory=lambda: ClosedLoopConfig(episodes=2, seed=EVAL_SEED))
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
            seed=1_500_000,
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
        tune=ClosedLoopConfig(tasks=SMOKE_TASKS, families=("action_noise",), episodes=1, seed=TUNE_SEED),
        evaluate=ClosedLoopConfig(tasks=SMOKE_TASKS, families=("nominal", "action_noise"), episodes=1),
        videos=0,
    ),
    # ``make demo``, sized for <= 25 minutes with the install on two cores: Runs A-D off (five more heads,
    # ~15 minutes: --preset full or ablate-risk), early stopping after 3 epochs without a better checkpoint
    # (5 in the benchmark), at most 10 successful restore points in the rescue test, four candidates (in
    # the benchmark's tuning, residual and replan at Phase 1's level changed no outcome and retry lost most;
    # resample@task: the task-conditioned gate) and the value gate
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
        tune=ClosedLoopConfig(episodes=3, seed=TUNE_SEED),
        evaluate=ClosedLoopConfig(episodes=20),
        videos=8,
    ),
}


class StageUI:
    """How the pipeline talks (silent by default): ``stage(i, n, title, path, reused)`` as each stage
    starts, ``progress(description, work)`` runs ``work(progress(done, total))``."""

    def stage(self, index: int, total: int, title: str, path: Path, reused: bool) -> None: ...

    def progress(self, description: str, work: Callable[[Callable[[int, int], None]], Any]) -> Any:
        return work(lambda done, total: None)


def run_pipeline(
    cfg: DemoConfig, out: str | Path, *, workers: int = 2, ui: StageUI | None = None
) -> dict[str, Any]:
    """Run (or reuse) every stage into ``out`` (one Ray runtime for all their pools); returns
    summary.json's content."""
    from vlashield.rollout.pool import ray_session

    with ray_session():
        return _run_stages(cfg, Path(out), workers, ui or StageUI())


def _run_stages(cfg: DemoConfig, out: Path, workers: int, ui: StageUI) -> dict[str, Any]:
    from vlashield.correction.phase2 import run_fit_subspace, run_potent, run_train_flow
    from vlashield.correction.rescue import run_rescue
    from vlashield.evaluation.closed_loop import evaluate_shield, shield_id
    from vlashield.evaluation.tuning import tune_shield
    from vlashield.policies.factory import load_policy
    from vlashield.report import build_report, write_summary
    from vlashield.risk.phase1 import run_ablation, run_phase1, too_small_for_phase1
    from vlashield.rollout.check import run_check
    from vlashield.rollout.collect import collect
    from vlashield.rollout.dataset import RolloutDataset

    started = time.time()
    atomic_write_text(out / "demo.config.json", json.dumps(config_to_dict(cfg), indent=2) + "\n")
    runner = StageRunner(out)
    data_dir, phase1_dir, shield_dir = out / "dataset", out / "phase1", out / TUNING
    policy_spec = cfg.collect.policy
    for loop in (cfg.tune, cfg.evaluate):
        if loop.policy != policy_spec:
            raise ValueError(f"the closed-loop policy {loop.policy!r} is not the collected {policy_spec!r}")
    total = 9

    def stage(index, name, title, path, config, work, depends=(), outputs=()):
        ui.stage(index, total, title, path, runner.is_done(name, config, depends, outputs))
        return runner.run(name, config, work, depends, outputs).result

    stage(
        1,
        "check",
        "benchmark check",
        out / "env_check.json",
        config_to_dict(cfg.check),
        lambda: _write_json(
            out / "env_check.json", ui.progress("benchmark check", lambda p: run_check(cfg.check, p))
        ),
        outputs=[out / "env_check.json"],
    )

    def do_collect():
        ui.progress("episodes", lambda p: collect(cfg.collect, data_dir, workers=workers, progress=p))
        dataset = RolloutDataset(data_dir, verify=True)
        splits = dataset.split(cfg.split)
        info = dataset.info()
        return {"info": info, "splits": {k: len(v) for k, v in splits.items()}}

    stage(
        2,
        "collect",
        "collection",
        data_dir,
        {"collect": config_to_dict(cfg.collect), "split": list(cfg.split)},
        do_collect,
        outputs=[data_dir],
    )
    dataset = RolloutDataset(data_dir)
    reason = too_small_for_phase1(dataset)
    if reason is not None:
        raise ValueError(f"the collection is too small for Phase 1: {reason}; collect more episodes")

    def do_phase1():
        ui.progress(
            "risk head epochs",
            lambda p: run_phase1(
                dataset, phase1_dir, cfg.phase1, epoch_progress=p, n_resamples=cfg.intervals_resamples
            ),
        )
        return {"summary": (phase1_dir / "summary.md").read_text()}

    stage(
        3,
        "phase1",
        "Phase 1 (probes, risk head, calibration, gate, baselines)",
        phase1_dir,
        {"train": config_to_dict(cfg.phase1), "intervals_resamples": cfg.intervals_resamples},
        do_phase1,
        depends=["collect"],
        outputs=[phase1_dir],
    )
    stage(
        4,
        "ablation",
        "Runs A-D (Table 3)",
        out / "ablation",
        {"train": config_to_dict(cfg.phase1), "on": cfg.ablation},
        lambda: {"runs": list(run_ablation(dataset, out / "ablation", cfg.phase1)) if cfg.ablation else []},
        depends=["collect"],
        outputs=[out / "ablation"] if cfg.ablation else [],  # off: nothing to keep, reused as done
    )
    policy = load_policy(policy_spec)

    def do_phase2():
        run_fit_subspace(dataset, phase1_dir)
        run_train_flow(dataset, phase1_dir, cfg.flow)
        ui.progress(
            "potent split episodes",
            lambda p: run_potent(dataset, phase1_dir, policy, per_task=cfg.potent_per_task, progress=p),
        )
        ui.progress(
            "rescue-test restore points", lambda p: run_rescue(dataset, phase1_dir, policy, cfg.rescue, p)
        )
        return {}

    stage(
        5,
        "phase2",
        "Phase 2 (subspace, conceptors, residual flows, potent split, rescue test)",
        phase1_dir / "corrector",
        {
            "flow": config_to_dict(cfg.flow),
            "potent_per_task": cfg.potent_per_task,
            "rescue": config_to_dict(cfg.rescue),
        },
        do_phase2,
        depends=["phase1"],
        outputs=[phase1_dir / "corrector"],
    )

    branch_dir = out / BRANCHES

    def save_paper_shield(folder: Path) -> Path:
        """The paper-faithful shield of Phase 1/2's run (its settings from val), saved to ``folder``."""
        from vlashield.evaluation.tuning import candidate_configs
        from vlashield.shield.artifact import build_shield, save_shield

        paper = candidate_configs(phase1_dir, dataset, ("paper",))["paper"]
        save_shield(build_shield(phase1_dir, policy, paper), folder, phase1_dir)
        return folder

    def do_branch():
        from vlashield.evaluation.branches import fit_value_shield, run_branches

        save_paper_shield(branch_dir / "shield")
        summaries = {}
        for split in ("train", "val"):
            summaries[split] = ui.progress(
                f"{split} branch points",
                lambda p, split=split: run_branches(
                    data_dir,
                    branch_dir / "shield",
                    dataclasses.replace(cfg.branch, split=split),
                    branch_dir / split,
                    workers=workers,
                    progress=p,
                ),
            )
        gate, figures = fit_value_shield(
            branch_dir / "train",
            branch_dir / "val",
            branch_dir / "shield",
            branch_dir / "value" / "shield",
            policy,
            cfg.value_gate,
        )
        return {"val": figures["val"], "threshold": gate.threshold, "min_p": gate.config.min_p}

    stage(
        6,
        "branch",
        "counterfactual branches and the learned value gate",
        branch_dir,
        {"branch": config_to_dict(cfg.branch), "value_gate": config_to_dict(cfg.value_gate)},
        do_branch if cfg.value_gate is not None else (lambda: {}),
        depends=["phase2"],
        outputs=[branch_dir] if cfg.value_gate is not None else [],
    )
    extra = {"value": branch_dir / "value" / "shield"} if cfg.value_gate is not None else {}
    view_dir = out / "view"  # paper/ (the paper-faithful shield), shield/ (with view rectification)
    if cfg.view is not None:
        extra[VIEW] = view_dir / "shield"

    def do_tune():
        if cfg.view is not None:
            from vlashield.correction.view import fit_view
            from vlashield.shield.artifact import with_view

            tasks = tuple(dict.fromkeys([*cfg.tune.tasks, *cfg.evaluate.tasks]))
            view = fit_view(policy, tasks, cfg.view)
            with_view(save_paper_shield(view_dir / "paper"), view, view_dir / "shield", policy)
        return ui.progress(
            "tuning pairs (per candidate)",
            lambda p: tune_shield(
                phase1_dir,
                dataset,
                policy,
                cfg.tune,
                shield_dir,
                names=cfg.candidates,
                extra=extra,
                workers=workers,
                progress=lambda name, done, n: p(done, n),
            ),
        )

    stage(
        7,
        "tune",
        "shield tuning on tuning seeds",
        shield_dir,
        {
            "closed_loop": config_to_dict(cfg.tune),
            "candidates": [*cfg.candidates, *extra],
            "view": None if cfg.view is None else config_to_dict(cfg.view),
        },
        do_tune,
        depends=["branch"],
        outputs=[shield_dir, view_dir] if cfg.view is not None else [shield_dir],
    )

    def do_evaluate():
        reports, evaluated = {}, {}  # shield id -> the arm that evaluated it
        for arm, folder in ARMS.items():
            if not (out / folder).exists():  # no value gate or view candidate in this config
                continue
            sid = shield_id(out / folder)
            same = evaluated.get(sid)
            if same is not None:  # the same shield (tuning chose the paper-faithful one): same pairs
                shutil.copytree(out / "closed_loop" / same, out / "closed_loop" / arm, dirs_exist_ok=True)
                reports[arm] = reports[same]
                continue
            evaluated[sid] = arm
            reports[arm] = ui.progress(
                f"{arm} shield pairs",
                lambda p, folder=folder, arm=arm: evaluate_shield(
                    out / folder,
                    cfg.evaluate,
                    out / "closed_loop" / arm,
                    workers=workers,
                    base_cache=out / "closed_loop" / "base_pairs.jsonl",
                    progress=p,
                ),
            )["shield"]
        return {"shields": reports}

    stage(
        8,
        "evaluate",
        "paired closed-loop evaluation on held-out seeds",
        out / "closed_loop",
        {"closed_loop": config_to_dict(cfg.evaluate)},
        do_evaluate,
        depends=["tune"],
        outputs=[out / "closed_loop"],
    )

    def do_report():
        if not cfg.videos:
            shutil.rmtree(out / "videos", ignore_errors=True)
            return {"videos": []}
        from vlashield.report.videos import film_pairs

        return {"videos": ui.progress("paired videos", lambda p: film_pairs(out, cfg.videos, progress=p))}

    stage(
        9,
        "report",
        "report (summary.json, figures, report.html, videos)",
        out / "report.html",
        {"videos": cfg.videos},
        do_report,
        depends=["evaluate", "check"],
        outputs=[out / "videos"] if cfg.videos else [],
    )
    summary = write_summary(out, wall_seconds=time.time() - started)
    build_report(out)
    return summary


def _write_json(path: Path, data: Any) -> Any:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")
    return data
