"""Scripted-expert demonstrations for behaviour cloning, recorded into an :class:`EpisodeStore`.

Schema ``vlashield.demos`` v1 (docs/datasets.md):

* steps: ``image.<camera>`` (T, H, W, 3) uint8, ``state`` (T, S) float32 (Meta-World S = 4: hand xyz
  m, gripper; LIBERO S = 8: LeRobot's LIBERO state), ``action`` (T, A) float32 the expert's clean action
  (the label; A = 4 Meta-World, 7 LIBERO), ``executed_action`` (T, A) float32 what the simulator
  received, ``step`` (T,) int32.

Experts: Meta-World's scripted policy per task; on LIBERO the bowl pick-and-place script
(:data:`~vlashield.policies.scripted.LIBERO_BOWL_TASKS`), observed at ``env``'s cameras and image size.
* episodes: ``task``, ``seed``, ``instruction``, ``success``, ``kept`` (only successful demos have steps),
  ``length``, ``start``, ``stop``, ``episode_index``.

``action_noise > 0`` injects Gaussian noise into the *executed* action while the label stays the expert's
clean action (DART-style), so the learned policy sees and learns to correct off-expert states.
Recording resumes: (task, seed) pairs already in the store are skipped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import zarr

from vlashield import seeds
from vlashield.config import config_to_dict
from vlashield.envs.metaworld_env import EnvConfig
from vlashield.envs.perturbations import ActionNoise, Nominal, PerturbedEnv
from vlashield.envs.tasks import DEFAULT_TASKS, canonical_task
from vlashield.policies.scripted import scripted_expert
from vlashield.rollout.episode import run_episode, task_env
from vlashield.rollout.store import EpisodeStore

__all__ = ["DemoArrays", "RecordConfig", "demo_cameras", "load_demos", "record_demos"]

DEMO_SCHEMA = "vlashield.demos"


@dataclass
class RecordConfig:
    """What to record: tasks, how many successful demos each, from which seeds, how observed."""

    tasks: tuple[str, ...] = DEFAULT_TASKS
    episodes_per_task: int = 50  # successful demonstrations kept per task
    seed: int = seeds.DEMOS.first  # task k tries seeds seed, seed+1, ... offset by k * seed_stride
    seed_stride: int = seeds.DEMOS.stride  # keeps the seed ranges of different tasks apart
    action_noise: float = 0.0  # std of noise on executed actions (labels stay clean)
    max_attempts_factor: int = 3  # give up on a task after this many attempts per wanted demo
    env: EnvConfig = field(default_factory=EnvConfig)

    def validate(self) -> None:
        self.tasks = tuple(canonical_task(task) for task in self.tasks)
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.action_noise < 0:
            raise ValueError(f"action_noise must be >= 0, got {self.action_noise}")


def record_demos(
    cfg: RecordConfig,
    out: str,
    *,
    allow_config_change: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> EpisodeStore:
    """Record ``cfg.episodes_per_task`` successful expert demos per task into the store at ``out``.

    ``progress(task, kept, wanted)`` is called after every attempt.
    """
    cfg.validate()
    store = EpisodeStore(out, DEMO_SCHEMA, config_to_dict(cfg), allow_config_change=allow_config_change)
    done = {(row["task"], row["seed"]) for row in store.episodes}
    for k, task in enumerate(cfg.tasks):
        noise = (
            ActionNoise(strength=cfg.action_noise, name="demo/action_noise")
            if cfg.action_noise
            else Nominal()
        )
        expert = scripted_expert(task)
        env = PerturbedEnv(task_env(task, cfg.env), noise)
        kept = sum(1 for row in store.episodes if row["task"] == task and row["kept"])
        first = cfg.seed + k * cfg.seed_stride
        for seed in range(first, first + cfg.episodes_per_task * cfg.max_attempts_factor):
            if kept >= cfg.episodes_per_task:
                break
            if (task, seed) in done:
                continue
            traj = run_episode(env, expert, seed, keep_images=True)
            n = traj.length if traj.success else 0
            steps = {f"image.{cam}": frames[:n] for cam, frames in traj.images.items()}
            steps |= {
                "state": traj.states[:n].astype(np.float32),
                "action": traj.actions[:n].astype(np.float32),
                "executed_action": traj.executed_actions[:n].astype(np.float32),
                "step": np.arange(n, dtype=np.int32),
            }
            row = {
                "task": task,
                "seed": seed,
                "instruction": traj.instruction,
                "success": traj.success,
                "kept": traj.success,
                "length": traj.length,
            }
            store.append(steps, row)
            kept += int(traj.success)
            if progress is not None:
                progress(task, kept, cfg.episodes_per_task)
        env.env.close()
    return store


@dataclass
class DemoArrays:
    """Every kept demonstration step of one or more stores, for behaviour cloning (N steps)."""

    images: np.ndarray  # (N, C, H, W, 3) uint8, cameras in the order asked for
    states: np.ndarray  # (N, S) float32
    chunks: np.ndarray  # (N, chunk_size, A) float32: actions t..t+chunk-1, padded with the episode's last
    instructions: list[str]  # (N,) the episode's instruction
    tasks: list[str]  # (N,)


def demo_cameras(paths: tuple[str, ...]) -> tuple[tuple[str, ...], int]:
    """The cameras and the image size (px) the demonstration stores at ``paths`` were recorded with
    (they must agree)."""
    seen = set()
    for path in paths:
        env = EpisodeStore(path, DEMO_SCHEMA, readonly=True).config["env"]
        seen.add((tuple(env["cameras"]), int(env["image_size"])))
    if len(seen) != 1:
        raise ValueError(
            f"the demonstration stores {list(paths)} were recorded with different cameras: {seen}"
        )
    return next(iter(seen))


def load_demos(paths: tuple[str, ...], cameras: tuple[str, ...], chunk_size: int) -> DemoArrays:
    """Read every kept demonstration of the stores at ``paths`` into memory."""
    images, states, chunks, instructions, tasks = [], [], [], [], []
    for path in paths:
        rows = [r for r in pq.read_table(Path(path) / "episodes.parquet").to_pylist() if r["kept"]]
        steps: Any = zarr.open_group(str(Path(path) / "steps.zarr"), mode="r")
        missing = [c for c in cameras if f"image.{c}" not in steps]
        if missing:
            raise ValueError(f"{path} has no images for camera(s) {missing}")
        arrays = {k: steps[k][:] for k in ("state", "action", *(f"image.{c}" for c in cameras))}
        for row in rows:
            a, b = row["start"], row["stop"]
            actions = arrays["action"][a:b]
            idx = np.minimum(np.arange(b - a)[:, None] + np.arange(chunk_size)[None], b - a - 1)
            chunks.append(actions[idx])
            states.append(arrays["state"][a:b])
            images.append(np.stack([arrays[f"image.{c}"][a:b] for c in cameras], axis=1))
            instructions += [row["instruction"]] * (b - a)
            tasks += [row["task"]] * (b - a)
    if not images:
        raise ValueError(f"no kept demonstrations in {list(paths)}")
    return DemoArrays(
        np.concatenate(images),
        np.concatenate(states),
        np.concatenate(chunks).astype(np.float32),
        instructions,
        tasks,
    )
