"""Closed-loop success of a policy per task, nominal and under each perturbation family.

Episode i of every (task, family) cell uses seed ``seed + i``: the same layouts, instructions and
perturbation draws for every policy evaluated with the same seed, so two evaluations are paired. A family
is represented by its continuous variant at the default strength. Episodes run on the shared worker
pool (:mod:`vlashield.rollout.pool`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vlashield import seeds
from vlashield.envs.perturbations import FAMILIES
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.rollout.pool import map_on_workers
from vlashield.stats import SuccessRate

__all__ = ["PolicyEvalConfig", "PolicyEvalWorker", "evaluate_policy"]


@dataclass
class PolicyEvalConfig:
    policy: str = "pretrained"  # a TinyVLA folder, or "pretrained" for the shipped weights
    tasks: tuple[str, ...] = DEFAULT_TASKS
    families: tuple[str, ...] = tuple(FAMILIES)
    episodes: int = 50
    seed: int = seeds.POLICY_EVAL.first
    workers: int = 2
    strengths: dict[str, float] = dataclasses.field(default_factory=dict)  # family -> override


class PolicyEvalWorker:
    """Runs episodes of one policy (loaded once per worker, one torch thread)."""

    def __init__(self, policy: str):
        import cv2
        import torch

        from vlashield.policies.factory import load_policy
        from vlashield.rollout.episode import EpisodeEnvs

        torch.set_num_threads(1)
        cv2.setNumThreads(1)  # the corruptions' and the rectifier's filters, one thread like torch
        self.policy = load_policy(policy)
        self.envs = EpisodeEnvs(self.policy)

    def run(self, task: str, family: str, strength: float | None, seeds: list[int]) -> tuple:
        """(family, task, successes per seed)."""
        from vlashield.rollout.episode import run_episode

        env = self.envs(task, family, strength)
        return family, task, [run_episode(env, self.policy, seed).success for seed in seeds]


def evaluate_policy(
    cfg: PolicyEvalConfig, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """``{family: {task: {success_rate, ci95, n}, "mean": rate}}`` plus the config."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    per_job = max(1, cfg.episodes // 5)
    jobs = []
    for family in cfg.families:
        for task in cfg.tasks:
            for lo in range(0, cfg.episodes, per_job):
                seeds = list(range(cfg.seed + lo, cfg.seed + min(cfg.episodes, lo + per_job)))
                jobs.append((family, task, seeds))
    results: dict[tuple[str, str], list[bool]] = {}
    cells = map_on_workers(
        PolicyEvalWorker,
        lambda i: (cfg.policy,),
        [(task, family, cfg.strengths.get(family), seeds) for family, task, seeds in jobs],
        workers=max(1, min(cfg.workers, os.cpu_count() or 1)),
        progress=progress,
    )
    for family, task, successes in cells:
        results.setdefault((family, task), []).extend(successes)
    report: dict[str, Any] = {"config": dataclasses.asdict(cfg)}
    for family in cfg.families:
        rates = {
            task: SuccessRate(sum(results[family, task]), len(results[family, task])) for task in cfg.tasks
        }
        report[family] = {task: rate.to_dict() for task, rate in rates.items()}
        report[family]["mean"] = sum(r.rate for r in rates.values()) / len(rates)
    return report
