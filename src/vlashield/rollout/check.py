"""The benchmark check: renderer in use, rendering speed per task, scripted-expert success per task
under nominal conditions and under each physically distinct perturbation variant at its default strength.
Meta-World's tasks, or LIBERO's bowl tasks (``libero_goal/1``: the ones with a scripted expert, rendered
with LIBERO's cameras).

The scripted expert reads the privileged state, not pixels, so vision-upstream families (blur, camera)
leave it untouched by construction; its rows show which perturbations do physical damage. A variant that
defeats even the expert (success < 0.8) makes failures no controller could avoid, which tell nothing
about a shield: the defaults are tuned so that it does not (docs/benchmark.md).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vlashield import seeds
from vlashield.envs import GL_BACKEND
from vlashield.envs.metaworld_env import EnvConfig
from vlashield.envs.perturbations import PerturbedEnv, make_variant
from vlashield.envs.tasks import DEFAULT_TASKS, is_libero
from vlashield.policies.scripted import scripted_expert
from vlashield.rollout.episode import run_episode, state_env, task_env
from vlashield.stats import SuccessRate

__all__ = [
    "CHECK_VARIANTS",
    "CheckConfig",
    "expert_success",
    "measure_steps_per_s",
    "rendered_config",
    "run_check",
]

# Nominal, each family's continuous variant, and the joint kicks (the one windowed variant with its own
# strength); the other windowed variants are weaker schedules of a continuous one.
CHECK_VARIANTS = (
    "nominal",
    "action_noise/continuous",
    "joint_noise/continuous",
    "joint_noise/intermittent",
    "image_blur/continuous",
    "camera_shift/continuous",
)


@dataclass
class CheckConfig:
    tasks: tuple[str, ...] = DEFAULT_TASKS
    variants: tuple[str, ...] = CHECK_VARIANTS
    episodes: int = 10  # seeded expert episodes per (task, variant)
    seed: int = seeds.CHECK.first  # episodes use seeds seed, seed+1, ...
    speed_steps: int = 300  # rendered control steps timed per task
    env: EnvConfig = field(default_factory=EnvConfig)


def rendered_config(task: str, env_cfg: EnvConfig) -> EnvConfig:
    """``env_cfg`` for ``task``: on a LIBERO task, LIBERO's cameras instead of Meta-World's."""
    from vlashield.envs.libero_env import LIBERO_CAMERAS

    cameras = LIBERO_CAMERAS if is_libero(task) else env_cfg.cameras
    return dataclasses.replace(env_cfg, task=task, cameras=cameras)


def measure_steps_per_s(env_cfg: EnvConfig, steps: int, seed: int = 0) -> float:
    """Control steps per second with an image rendered every step (expert actions, resets excluded)."""
    env = task_env(env_cfg.task, env_cfg)
    expert = scripted_expert(env_cfg.task)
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


def expert_success(
    variant: str,
    episodes: int,
    seed: int,
    strength: float | None = None,
    tasks: tuple[str, ...] = DEFAULT_TASKS,
) -> dict[str, dict]:
    """{task: success rate dict} of the scripted expert under ``variant`` (seeds ``seed, seed+1, ...``).

    The expert is state-based: these runs render no pixels (image hooks then see no images)."""
    out = {}
    for task in tasks:
        copy = state_env(task)
        env = PerturbedEnv(copy, make_variant(variant, strength, task))
        expert = scripted_expert(task)
        wins = sum(run_episode(env, expert, seed + i).success for i in range(episodes))
        out[task] = SuccessRate(wins, episodes).to_dict()
        copy.close()
    return out


def run_check(cfg: CheckConfig, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the check; returns the JSON report (keys ``renderer``, ``steps_per_s``, ``expert_success``).

    ``progress(done, total)`` is called after every (task, variant) cell.
    """
    report: dict[str, Any] = {
        "renderer": GL_BACKEND,
        "image_size": cfg.env.image_size,
        "cameras": sorted({c for t in cfg.tasks for c in rendered_config(t, cfg.env).cameras}),
        "fast_render": cfg.env.fast_render,
        "steps_per_s": {},
        "expert_success": {variant: {} for variant in cfg.variants},
        "episodes": cfg.episodes,
        "seed": cfg.seed,
    }
    cells = 0
    for task in cfg.tasks:
        env_cfg = rendered_config(task, cfg.env)
        report["steps_per_s"][task] = measure_steps_per_s(env_cfg, cfg.speed_steps)
        for variant in cfg.variants:
            report["expert_success"][variant] |= expert_success(
                variant, cfg.episodes, cfg.seed, tasks=(task,)
            )
            cells += 1
            if progress is not None:
                progress(cells, len(cfg.tasks) * len(cfg.variants))
    return report
