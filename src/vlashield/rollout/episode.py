"""Run one seeded episode of a policy in a (perturbed) environment and keep what labelling needs."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlashield.envs.metaworld_env import EnvSnapshot, PhysicsSignals
from vlashield.envs.perturbations import PerturbedEnv, make_variant
from vlashield.policies.base import Policy, SitePolicy

__all__ = [
    "EpisodeEnvs",
    "Trajectory",
    "digest",
    "observation_digest",
    "observed_env",
    "run_episode",
    "same_observation",
    "state_env",
    "task_env",
]


@dataclass
class Trajectory:
    """One episode of T control steps. Arrays are indexed by step t = 0..T-1.

    ``states[t]`` and ``images[cam][t]`` are what the policy saw when it chose ``actions[t]``;
    ``signals[t]`` are the physics read-outs *after* step t; ``snapshots[t]`` (if kept) is the full
    simulator state *before* step t, for counterfactual replays.
    """

    task: str
    seed: int
    variant: str
    instruction: str
    states: np.ndarray  # (T, S) float32: Meta-World (T, 4) hand xyz (m), gripper; LIBERO (T, 8)
    actions: np.ndarray  # (T, A) float64: what the policy asked for (A = 4 Meta-World, 7 LIBERO)
    executed_actions: np.ndarray  # (T, A) float64: what the simulator received
    perturbed: np.ndarray  # (T,) bool: a perturbation was active at step t
    signals: list[PhysicsSignals]
    success: bool
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    snapshots: list[EnvSnapshot] | None = None
    max_steps: int = 0
    observations: list[str] | None = None  # (if kept) digests of what the env gave at t (observation_digest)

    @property
    def length(self) -> int:
        return len(self.actions)

    def signal(self, name: str) -> np.ndarray:
        """One physics signal over the episode, stacked: ``(T, ...)``."""
        return np.array([getattr(s, name) for s in self.signals])


def digest(*arrays: np.ndarray) -> str:
    """An 8-hex digest of the arrays' bytes (pairing checks compare these, step by step)."""
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:8]


def observation_digest(obs: dict[str, Any]) -> str:
    """``"<state>:<images>"``: the digests of an observation's state (float32) and of every camera's
    image in camera order, or ``"<state>:-"`` when no one read the images (an environment renders them
    only when read: a policy between chunks does not look). Compare two with :func:`same_observation`."""
    images = obs["images"]
    state = digest(np.asarray(obs["state"], dtype=np.float32))
    if not getattr(images, "rendered", True):
        return f"{state}:-"
    return f"{state}:{digest(*(np.asarray(images[c]) for c in sorted(images)))}"


def same_observation(a: str, b: str) -> bool:
    """Whether two :func:`observation_digest` s agree: the same state, and the same images wherever both
    steps rendered them."""
    (state_a, images_a), (state_b, images_b) = a.split(":"), b.split(":")
    return state_a == state_b and (images_a == images_b or "-" in (images_a, images_b))


def task_env(task: str, config: Any):
    """The task's environment (Meta-World, or LIBERO for ``<suite>/<index>``) observed as ``config`` (an
    :class:`~vlashield.envs.metaworld_env.EnvConfig`) says: its cameras, image size and horizon apply to
    both, its other fields to Meta-World only."""
    from vlashield.envs.tasks import is_libero

    if is_libero(task):
        from vlashield.envs.libero_env import LiberoConfig, LiberoTaskEnv

        suite, _, index = task.partition("/")
        cfg = LiberoConfig(suite, int(index), config.cameras, config.image_size, config.max_steps or 0)
        return LiberoTaskEnv(cfg)
    from vlashield.envs.metaworld_env import MetaWorldTaskEnv

    return MetaWorldTaskEnv(dataclasses.replace(config, task=task))


def state_env(task: str, max_steps: int | None = None):
    """A copy of ``task`` for controllers that read the state, not pixels (scripted experts, replays):
    Meta-World renders nothing; LIBERO keeps its cameras at the smallest size (rendered only if read)."""
    from vlashield.envs.libero_env import LIBERO_CAMERAS
    from vlashield.envs.metaworld_env import EnvConfig
    from vlashield.envs.tasks import is_libero

    config = EnvConfig(task=task, max_steps=max_steps, render=False)
    if is_libero(task):
        config = dataclasses.replace(config, cameras=LIBERO_CAMERAS, image_size=16)
    return task_env(task, config)


def observed_env(task: str, policy: SitePolicy):
    """The task's environment rendered the way ``policy`` sees it (its cameras and image size); a policy
    that declares another simulator's action space is refused."""
    from vlashield.envs.actions import task_action_space
    from vlashield.envs.metaworld_env import EnvConfig

    declared, runs_in = policy.action_space.name, task_action_space(task).name
    if declared not in ("generic", runs_in):
        raise ValueError(
            f"this {policy.name} policy acts in {declared} actions, and {task} is a {runs_in} task: "
            "a policy trained for another simulator"
        )
    seen = policy.observation
    return task_env(task, EnvConfig(cameras=seen.cameras, image_size=seen.image_size))


def first_images(
    tasks: Sequence[str], policy: SitePolicy, variant: str, seed: int, n: int, strength: float | None = None
) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """{(task, seed): {camera: (S, S, 3) uint8}}: the first observation of ``variant`` (at ``strength``,
    None: its default) under seeds ``seed`` .. ``seed + n - 1`` of each task, as ``policy`` sees it."""
    out = {}
    for task in tasks:
        env = PerturbedEnv(observed_env(task, policy), make_variant(variant, strength, task))
        for s in range(seed, seed + n):
            obs, _ = env.reset(s)
            out[task, s] = {c: np.asarray(obs["images"][c]) for c in obs["images"]}
        env.env.close()
    return out


class EpisodeEnvs:
    """``envs(task, variant)``: the perturbed environment of an episode as ``policy`` sees it; one rendered
    task environment per task, made on first use and reused by every later episode of that task."""

    def __init__(self, policy: SitePolicy):
        self.policy = policy
        self._tasks: dict[str, Any] = {}

    def __call__(self, task: str, variant: str, strength: float | None = None) -> PerturbedEnv:
        if task not in self._tasks:
            self._tasks[task] = observed_env(task, self.policy)
        return PerturbedEnv(self._tasks[task], make_variant(variant, strength, task))


def run_episode(
    env: PerturbedEnv,
    policy: Policy,
    seed: int,
    *,
    keep_images: bool = False,
    keep_snapshots: bool = False,
    keep_digests: bool = False,
    on_step: Callable[[int, dict[str, Any], np.ndarray], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> Trajectory:
    """Roll ``policy`` out from ``seed`` until success, the horizon, or ``stop()`` (checked after each
    step: a shield's safe stop ends the episode as not a success).

    ``on_step(t, obs, action)`` is called after the policy acted and before the simulator steps (capture
    hooks attach here). ``keep_digests``: the :func:`observation_digest` of each step's observation,
    its state read before the policy (or a shield) acted and its images after, so only the images
    someone read are rendered and digested.
    """
    obs, _ = env.reset(seed)
    policy.reset(seed)
    states, actions, executed, perturbed, signals = [], [], [], [], []
    images: dict[str, list[np.ndarray]] = {cam: [] for cam in obs["images"]} if keep_images else {}
    snapshots: list[EnvSnapshot] | None = [] if keep_snapshots else None
    observations: list[str] | None = [] if keep_digests else None
    success = False
    while True:
        # the state as the environment gave it, kept only where digests are
        given = {**obs, "state": np.array(obs["state"], copy=True)} if observations is not None else obs
        action = np.asarray(policy.select_action(obs), dtype=np.float64)
        if on_step is not None:
            on_step(env.env.t, obs, action)
        if observations is not None:
            observations.append(observation_digest(given))
        if snapshots is not None:
            snapshots.append(env.env.snapshot())
        states.append(obs["state"])
        for cam, frames in images.items():
            frames.append(obs["images"][cam])
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        executed.append(info["executed_action"])
        perturbed.append(info["perturbed"])
        signals.append(env.env.physics_signals())
        if terminated:
            success = True
            break
        if truncated or (stop is not None and stop()):
            break
    return Trajectory(
        task=env.env.spec.name,
        seed=int(seed),
        variant=env.name,
        instruction=obs["instruction"],
        states=np.stack(states),
        actions=np.stack(actions),
        executed_actions=np.stack(executed),
        perturbed=np.array(perturbed, dtype=bool),
        signals=signals,
        success=success,
        images={cam: np.stack(frames) for cam, frames in images.items()},
        snapshots=snapshots,
        max_steps=env.env.max_steps,
        observations=observations,
    )
