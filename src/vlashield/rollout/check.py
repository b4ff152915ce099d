"""The benchmark check: renderer in use, rendering speed per task, scripted-expert success per task
under nominal conditions and under each perturbation family at its default strength.

The scripted expert reads the privileged state, not pixels, so vision-upstream families (blur, camera)
leave it untouched by construction; its rows show which perturbations do physical damage.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vlashield.envs import GL_BACKEND
from vlashield.envs.metaworld_env import EnvConfig, MetaWorldTaskEnv
from vlashield.envs.perturbations import FAMILIES, PerturbedEnv, make_variant
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.evaluation.stats import SuccessRate
from vlashield.policies.scripted import ScriptedExpert
from vlashield.rollout.episode import run_episode

__all__ = ["CheckConfig", "measure_steps_per_s", "run_check"]


@dataclass
class CheckConfig:
    tasks: tuple[str, ...] = DEFAULT_TASKS
    families: tuple[str, ...] = tuple(FAMILIES)
    episodes: int = 10  # seeded expert episodes per (task, family)
    seed: int = 10_000  # episodes use seeds seed, seed+1, ...
    speed_steps: int = 300  # rendered control steps timed per task
    env: EnvConfig = field(default_factory=EnvConfig)


def measure_steps_per_s(env_cfg: EnvConfig, steps: int, seed: int = 0) -> float:
    """Control steps per second with an image rendered every step (expert actions, resets excluded)."""
    env = MetaWorldTaskEnv(env_cfg)
    expert = ScriptedExpert(env_cfg.task)
    elapsed, done = 0.0, 0
    obs, _ = env.reset(seed)
    while done < steps:
        start = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(expert.select_action(obs))
        dict(obs["images"])  # images render lazily: force this step's frame
        elapsed += time.perf_counter() - start
        done += 1
        if terminated or truncated:
            seed += 1
            obs, _ = env.reset(seed)
    env.close()
    return done / elapsed


def run_check(cfg: CheckConfig, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the check; returns the JSON report (keys ``renderer``, ``steps_per_s``, ``expert_success``).

    ``progress(done, total)`` is called after every (task, family) cell.
    """
    report: dict[str, Any] = {
        "renderer": GL_BACKEND,
        "image_size": cfg.env.image_size,
        "cameras": list(cfg.env.cameras),
        "fast_render": cfg.env.fast_render,
        "steps_per_s": {},
        "expert_success": {family: {} for family in cfg.families},
        "episodes": cfg.episodes,
        "seed": cfg.seed,
    }
    cells = 0
    for task in cfg.tasks:
        env_cfg = dataclasses.replace(cfg.env, task=task)
        report["steps_per_s"][task] = measure_steps_per_s(env_cfg, cfg.speed_steps)
        # The expert is state-based: success runs need no pixels (image hooks then see no images).
        state_env = MetaWorldTaskEnv(dataclasses.replace(env_cfg, render=False))
        expert = ScriptedExpert(task)
        for family in cfg.families:
            env = PerturbedEnv(state_env, make_variant(family))
            wins = sum(run_episode(env, expert, cfg.seed + i).success for i in range(cfg.episodes))
            report["expert_success"][family][task] = SuccessRate(wins, cfg.episodes).to_dict()
            cells += 1
            if progress is not None:
                progress(cells, len(cfg.tasks) * len(cfg.families))
        state_env.close()
    return report
