"""Closed-loop success of a policy per task, nominal and under each perturbation family.

Episode i of every (task, family) cell uses seed ``seed + i``: the same layouts, instructions and
perturbation draws for every policy evaluated with the same seed, so two evaluations are paired. A family
is represented by its continuous variant at the default strength. Episodes are spread over worker
processes (one torch thread each).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from vlashield.envs.perturbations import FAMILIES, PerturbedEnv, make_variant
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.evaluation.stats import SuccessRate

__all__ = ["PolicyEvalConfig", "evaluate_policy"]


@dataclass
class PolicyEvalConfig:
    policy: str = "pretrained"  # a TinyVLA folder, or "pretrained" for the shipped weights
    tasks: tuple[str, ...] = DEFAULT_TASKS
    families: tuple[str, ...] = tuple(FAMILIES)
    episodes: int = 50
    seed: int = 500_000  # far from the demonstration seeds (0-300 + task offsets of 100,000)
    workers: int = 2
    strengths: dict[str, float] = dataclasses.field(default_factory=dict)  # family -> override


_POLICY: dict[str, Any] = {}


def _load(path: str):
    """The policy at ``path``, loaded once per worker process (one torch thread)."""
    import torch

    from vlashield.policies.tinyvla import load_policy

    if path not in _POLICY:
        torch.set_num_threads(1)
        _POLICY[path] = load_policy(path)
    return _POLICY[path]


def run_cell(
    policy_path: str, task: str, family: str, strength: float | None, seeds: list[int]
) -> list[bool]:
    """Successes of the policy on ``task`` under ``family`` for each seed (runs in a worker)."""
    from vlashield.envs.metaworld_env import EnvConfig, MetaWorldTaskEnv
    from vlashield.rollout.episode import run_episode

    policy = _load(policy_path)
    cfg = policy.config
    env_cfg = EnvConfig(task=task, cameras=cfg.cameras, image_size=cfg.image_size)
    env = PerturbedEnv(MetaWorldTaskEnv(env_cfg), make_variant(family, strength, task))
    try:
        return [run_episode(env, policy, seed).success for seed in seeds]
    finally:
        env.env.close()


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
    workers = max(1, min(cfg.workers, os.cpu_count() or 1))
    # spawn, not fork: a forked child would inherit the parent's GL and torch thread state
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {
            pool.submit(run_cell, cfg.policy, task, family, cfg.strengths.get(family), seeds): (family, task)
            for family, task, seeds in jobs
        }
        for done, future in enumerate(as_completed(futures), start=1):
            results.setdefault(futures[future], []).extend(future.result())
            if progress is not None:
                progress(done, len(jobs))
    report: dict[str, Any] = {"config": dataclasses.asdict(cfg)}
    for family in cfg.families:
        cells = {
            task: SuccessRate(sum(results[family, task]), len(results[family, task])) for task in cfg.tasks
        }
        report[family] = {task: rate.to_dict() for task, rate in cells.items()}
        report[family]["mean"] = sum(r.rate for r in cells.values()) / len(cells)
    return report
