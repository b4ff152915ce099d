"""Counterfactual replays from saved simulator states, episode labelling built on them, and the replay
of a stored episode from its seed (where the rescue test and the branches restore from)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from vlashield.envs.metaworld_env import EnvSnapshot
from vlashield.policies.base import Policy
from vlashield.policies.scripted import scripted_expert
from vlashield.rollout.episode import Trajectory, state_env
from vlashield.rollout.labels import EpisodeOutcome, LabelConfig, classify_episode, step_labels

__all__ = [
    "REPLAY_ATOL",
    "CounterfactualReplayer",
    "continue_from",
    "label_trajectory",
    "replay_stored",
    "replayer_for",
    "use_replay_threads",
]

REPLAY_ATOL = 1e-5  # replayed vs stored float32 actions


def use_replay_threads() -> None:
    """One torch thread in this process, as the collection's workers had: a replay's floats depend on
    the thread count (with two threads most replays of a collection leave their episode within 50 steps)."""
    import torch

    torch.set_num_threads(1)


def replay_stored(
    env: Any,
    act: Callable[[dict[str, Any]], np.ndarray],
    episode: dict[str, Any],
    stored: np.ndarray,
    steps: int,
    visit: Callable[[int, dict[str, Any]], dict[str, Any] | None] | None = None,
) -> dict[str, Any]:
    """Reset ``env`` to ``episode``'s seed and take its first ``steps`` steps with ``act`` (the frozen
    policy, reset by the caller), checking each action against the ``stored`` (T, A) ones; returns the
    observation at ``steps``. ``visit(t, obs)`` runs before the action of every step t; one that
    branches there restores the simulator and the policy and returns the observation the restore gave
    (the replay goes on from it: images are rendered lazily, from the simulator as it is). A replay
    that leaves the stored episode is an error: its seed does not reproduce it (another policy, or a
    collection whose chunk noise was not keyed on the step)."""
    obs, _ = env.reset(int(episode["seed"]))
    for t in range(steps):
        if visit is not None:
            obs = visit(t, obs) or obs
        action = act(obs)
        if not np.allclose(np.asarray(action, dtype=np.float32), stored[t], atol=REPLAY_ATOL):
            raise RuntimeError(f"the replay of {episode['id']} left the stored episode at step {t}")
        obs, *_ = env.step(action)
    return obs


def continue_from(
    env: Any,
    obs: dict[str, Any],
    act: Callable[[dict[str, Any]], np.ndarray],
    stop: Callable[[], bool] = lambda: False,
) -> tuple[bool, list[np.ndarray]]:
    """Run ``act`` from ``obs`` (a restored state's observation) until success, the horizon, or ``stop()``
    (checked before each step: a safe stop); returns (success, the actions taken)."""
    actions = []
    while not stop():
        action = act(obs)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return bool(terminated), actions
    return False, actions


class CounterfactualReplayer:
    """Restores a snapshot into a render-free copy of the task and runs a reference policy unperturbed.

    The reference defaults to the task's scripted expert (Meta-World's, or LIBERO's bowl expert, which
    restarts its script from the restored state): "recoverable" then means physically recoverable by a
    competent controller, not by the (possibly weaker) policy under test.
    """

    def __init__(self, task: str, max_steps: int | None = None, reference: Policy | None = None):
        self.env = state_env(task, max_steps)
        self.reference = reference or scripted_expert(task)
        self._seed: int | None = None  # the episode the copy was last reset to

    def succeeds_from(self, snapshot: EnvSnapshot) -> bool:
        """Can the reference finish the task from ``snapshot`` within the episode's remaining steps?"""
        if self._seed != snapshot.seed:  # the episode's layout first (LIBERO keeps it outside the state)
            self.env.reset(snapshot.seed)
            self._seed = snapshot.seed
        self.env.restore(snapshot)
        self.reference.reset(snapshot.seed)
        obs = self.env.observe()
        while self.env.t < self.env.max_steps:
            obs, _, terminated, _, _ = self.env.step(self.reference.select_action(obs))
            if terminated:
                return True
        return False

    def recoverable_fn(self, traj: Trajectory) -> Callable[[int], bool]:
        if traj.snapshots is None:
            raise ValueError(
                "counterfactual labelling needs the trajectory's snapshots (keep_snapshots=True)"
            )
        snapshots = traj.snapshots
        return lambda t: t < len(snapshots) and self.succeeds_from(snapshots[t])

    def close(self) -> None:
        self.env.close()


def replayer_for(task: str) -> CounterfactualReplayer | None:
    """The task's counterfactual replayer where a scripted expert exists (every Meta-World task, LIBERO's
    bowl tasks), else None: timeouts there get the stall rule's t_f."""
    from vlashield.policies.scripted import has_scripted_expert

    return CounterfactualReplayer(task) if has_scripted_expert(task) else None


def label_trajectory(
    traj: Trajectory,
    cfg: LabelConfig,
    *,
    liftable: bool,
    replayer: CounterfactualReplayer | None = None,
) -> tuple[EpisodeOutcome, dict[str, np.ndarray]]:
    """Outcome and per-step labels of ``traj`` (counterfactual t_f where a replayer and snapshots exist)."""
    recoverable = replayer.recoverable_fn(traj) if replayer is not None and traj.snapshots else None
    outcome = classify_episode(traj, cfg, liftable=liftable, recoverable=recoverable)
    return outcome, step_labels(outcome, traj.length, cfg.horizon)
