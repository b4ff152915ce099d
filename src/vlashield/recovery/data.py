"""Recovery data: what the scripted expert does from the states the frozen policy fails from.

For the failed episodes of ``families`` in the chosen splits, restore points are every ``every``-th step
of the window [t_f - horizons * H, t_f] (``failing``); for successful episodes of any family,
``safe_points`` steps drawn at random (seeded) (``safe``), from ``safe_episodes`` of them drawn at random
where set. Points lie on chunk boundaries (multiples of
the policy's ``n_action_steps``), where the policy computes a new chunk, so a correction acting there
changes the chunk the policy acts on.

Each episode is replayed once from its seed with the frozen policy (its actions checked against the
stored ones), and at each of its points, from the identical saved state:

- the policy's own chunk at this step's noise and the records of the candidate correction sites for
  that chunk (each the mean over tokens and denoising steps, as the monitor reads it);
- the scripted expert's next chunk: its first ``chunk_size`` actions from the state, perturbations on
  (DAgger-style relabelling: what the policy should have output there);
- for failing points, whether the expert then succeeds from the state (``expert_success``): the states
  a correction can be asked to recover from;
- the observation (every camera's image, the state, the instruction) and the chunk noise, so that a
  correction can be trained through the frozen policy at this very input.

Stored as an :class:`~vlashield.rollout.store.EpisodeStore` (schema ``recovery``, one row per point,
arrays of length 1), appended point by point: a killed run resumes where it stopped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_to_dict
from vlashield.policies.base import SitePolicy
from vlashield.rollout.dataset import RolloutDataset
from vlashield.rollout.store import EpisodeStore

__all__ = [
    "SCHEMA",
    "Recorder",
    "RecoveryConfig",
    "RecoveryData",
    "collect_recovery",
    "point_row",
    "recovery_points",
    "replay_points",
]

SCHEMA = "recovery"


@dataclass
class RecoveryConfig:
    sites: tuple[str, ...] = ()  # candidate correction sites whose records are kept; () = the capture sites
    every: int = 4  # steps between failing points (rounded to chunk boundaries)
    horizons: int = 2  # the failing window reaches horizons * H steps before t_f
    safe_points: int = 2  # random points per successful episode
    safe_episodes: int | None = None  # successful episodes drawn from (seeded); None = all
    families: tuple[str, ...] = ("action_noise", "joint_noise")  # of the failed episodes
    splits: tuple[str, ...] = ("train", "val")
    seed: int = 0

    def validate(self) -> None:
        if self.every < 1 or self.horizons < 1 or self.safe_points < 0:
            raise ValueError("every and horizons must be >= 1 and safe_points >= 0")
        unknown = sorted(set(self.splits) - {"train", "val", "test"})
        if unknown:
            raise ValueError(f"unknown splits {unknown}; valid: train, val, test")


def recovery_points(
    episodes: list[dict[str, Any]], horizon: int, n_action_steps: int, cfg: RecoveryConfig
) -> list[dict[str, Any]]:
    """Restore points (module doc): ``{"episode", "step", "kind"}``, sorted by episode then step."""
    rng = np.random.default_rng(cfg.seed)

    def chunked(t: int) -> int:  # the chunk boundary at or below step t
        return int(t) // n_action_steps * n_action_steps

    successes = [e["id"] for e in episodes if e["success"]]
    if cfg.safe_episodes is not None and cfg.safe_episodes < len(successes):
        successes = list(rng.choice(successes, size=cfg.safe_episodes, replace=False))
    points = []
    for e in episodes:
        if not e["success"] and e["family"] in cfg.families:
            first = max(int(e["t_f"]) - cfg.horizons * horizon, 0)
            steps = sorted({chunked(t) for t in range(first, int(e["t_f"]) + 1, cfg.every)})
            points += [{"episode": e, "step": t, "kind": "failing"} for t in steps if t < e["length"]]
        elif e["id"] in successes:
            last = max(int(e["length"]) - 1, 1)
            steps = sorted({chunked(t) for t in rng.integers(0, last, size=cfg.safe_points)})
            points += [{"episode": e, "step": t, "kind": "safe"} for t in steps]
    return points


class RecoveryData:
    """A recovery store read back: ``rows`` (one per point) and ``arrays`` (key -> (N, ...))."""

    KEYS = ("images", "state", "noise", "own_chunk", "expert_chunk")  # and site.<name> (N, D) per site

    def __init__(self, path: str | Path):
        store = EpisodeStore(path, SCHEMA, readonly=True)
        self.path, self.config = Path(path), store.config
        self.rows = store.episodes
        total = store.total_steps
        if total == 0:
            raise ValueError(f"{path} holds no recovery points")
        self.sites = tuple(self.config["sites"])
        keys = (*self.KEYS, *(f"site.{s}" for s in self.sites))
        self.arrays = {k: np.asarray(store.steps[k][:total]) for k in keys}

    @classmethod
    def union(cls, parts: list[RecoveryData]) -> RecoveryData:
        """The points of several stores (a collection and its DAgger rounds) as one; sites must agree."""
        if not parts or any(p.sites != parts[0].sites for p in parts):
            raise ValueError("a union needs stores recorded at the same sites")
        joined = object.__new__(cls)
        joined.path, joined.config, joined.sites = parts[0].path, parts[0].config, parts[0].sites
        joined.rows = [r for p in parts for r in p.rows]
        joined.arrays = {k: np.concatenate([p.arrays[k] for p in parts]) for k in parts[0].arrays}
        return joined

    def observation(self, i: int, cameras: tuple[str, ...]) -> dict[str, Any]:
        """Point i's observation as the policy read it (``cameras``: its cameras, in the stored order)."""
        images = dict(zip(cameras, self.arrays["images"][i], strict=True))
        state, instruction = self.arrays["state"][i], self.rows[i]["instruction"]
        return {"images": images, "state": state, "instruction": instruction}

    def policy_state(self, i: int) -> dict[str, Any]:
        """The policy state (``SitePolicy.set_state``) that draws point i's chunk at its stored noise."""
        return {"queue": [], "seed": int(self.rows[i]["seed"]), "step": int(self.rows[i]["step"])}

    def select(self, split: str, kind: str | None = None) -> np.ndarray:
        """Indices of the points of ``split`` (and ``kind``)."""
        return np.asarray(
            [i for i, r in enumerate(self.rows) if r["split"] == split and kind in (None, r["kind"])], int
        )


def replay_points(
    dataset: RolloutDataset,
    policy: SitePolicy,
    points: dict[str, dict[int, dict[str, Any]]],
    at: Callable[[Any, dict[str, Any], dict[str, Any], Any, dict[str, Any]], None],
) -> None:
    """Replay each episode of ``points`` (episode id -> {step: point}) from its seed and call
    ``at(env, obs, point, snapshot, policy_state)`` before the action of each point's step; ``at`` may step
    the simulator and the policy from there (restoring them from the snapshot and the state between
    branches): both are put back before the replay goes on."""
    from vlashield.rollout.episode import EpisodeEnvs
    from vlashield.rollout.replay import replay_stored

    by_id, envs = {e["id"]: e for e in dataset.episodes}, EpisodeEnvs(policy)
    for episode_id, by_step in points.items():
        e = by_id[episode_id]
        env = envs(e["task"], e["variant"])
        policy.reset(int(e["seed"]))

        def visit(t: int, obs: dict[str, Any], env=env, by_step=by_step) -> dict[str, Any] | None:
            if t not in by_step:
                return None
            snapshot, state = env.snapshot(), policy.get_state()
            at(env, obs, by_step[t], snapshot, state)
            restored = env.restore(snapshot)
            policy.set_state(state)
            return restored

        stored = dataset.episode_steps(e, "action")
        replay_stored(env, policy.select_action, e, stored, max(by_step) + 1, visit)


def point_row(e: dict[str, Any], split: str, t: int, kind: str, rescued: bool | None,
              instruction: str) -> dict[str, Any]:  # fmt: skip
    """The store's row of a point at step ``t`` of episode ``e``."""
    return {
        "episode": e["id"], "task": e["task"], "variant": e["variant"], "family": e["family"],
        "seed": int(e["seed"]), "split": split, "step": int(t), "t_f": int(e["t_f"]), "kind": kind,
        "failure_type": e.get("failure_type") or "", "expert_success": rescued, "instruction": instruction,
    }  # fmt: skip


class Recorder:
    """Records the points of one policy's episodes (module doc)."""

    def __init__(self, policy: SitePolicy, sites: tuple[str, ...]):
        self.policy, self.sites = policy, sites
        self.experts: dict[str, Any] = {}

    def record(
        self, env, obs: dict[str, Any], e: dict[str, Any], kind: str, snapshot
    ) -> tuple[dict, bool | None]:
        """The point's arrays (length 1) and, for a failing point, whether the expert succeeds from it."""
        from vlashield.policies.scripted import scripted_expert
        from vlashield.rollout.replay import continue_from

        noise = self.policy.noise()
        with self.policy.read(self.sites) as capture:
            own = self.policy.predict_action_chunk(obs)[0]
        records = {f"site.{s}": r[:1].numpy().astype(np.float32) for s, r in capture.latest().items()}
        if e["task"] not in self.experts:
            self.experts[e["task"]] = scripted_expert(e["task"])
        expert = self.experts[e["task"]]
        expert.reset(int(e["seed"]))
        chunk, current = [], obs
        for _ in range(own.shape[0]):
            action = np.asarray(expert.select_action(current), dtype=np.float64)
            chunk.append(action)
            current, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        chunk += [chunk[-1]] * (own.shape[0] - len(chunk))  # an episode ending inside the chunk
        rescued = None
        if kind == "failing":
            rescued = bool(continue_from(env, env.restore(snapshot), expert.select_action)[0])
        images = np.stack([obs["images"][c] for c in self.policy.observation.cameras])
        arrays = {
            "images": images[None],
            "state": np.asarray(obs["state"], np.float32)[None],
            "noise": noise.numpy().astype(np.float32),
            "own_chunk": own.astype(np.float32)[None],
            "expert_chunk": np.clip(np.stack(chunk), -1, 1).astype(np.float32)[None],
            **records,
        }
        return arrays, rescued


def collect_recovery(
    dataset: RolloutDataset,
    policy: SitePolicy,
    out: str | Path,
    cfg: RecoveryConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Record every restore point of ``cfg.splits`` into the store at ``out`` (module doc; resumes);
    returns counts per split and kind and the expert's success from the failing points."""
    from vlashield.rollout.collect import CHUNK_NOISE
    from vlashield.rollout.replay import use_replay_threads

    cfg = cfg or RecoveryConfig()
    cfg.validate()
    use_replay_threads()
    if dataset.manifest.get("chunk_noise") != CHUNK_NOISE:
        raise ValueError(f"{dataset.path}'s episodes cannot be replayed from their seeds; collect it again")
    if dataset.manifest["policy_fingerprint"] != policy.fingerprint():
        raise ValueError(f"{dataset.path} was collected with another policy than the one given")
    sites = cfg.sites or tuple(policy.capture_sites)
    unknown = [s for s in sites if s not in policy.sites]
    if unknown:
        raise ValueError(f"sites {unknown} are not the policy's: {', '.join(policy.sites)}")
    horizon = int(dataset.manifest["config"]["labels"]["horizon"])
    # options left unset are not recorded, so stores made before an option existed still resume
    made_with = {"recovery": {k: v for k, v in config_to_dict(cfg).items() if v is not None},
                 "sites": list(sites), "dataset": dataset.path.name,
                 "policy_fingerprint": dataset.manifest["policy_fingerprint"]}  # fmt: skip
    store = EpisodeStore(out, SCHEMA, made_with)
    done = {(r["episode"], r["step"]) for r in store.episodes}
    points: list[dict[str, Any]] = []
    for split in cfg.splits:
        for p in recovery_points(dataset.split_episodes(split), horizon, policy.n_action_steps, cfg):
            points.append(p | {"split": split})
    todo: dict[str, dict[int, dict[str, Any]]] = {}
    for p in points:
        if (p["episode"]["id"], p["step"]) not in done:
            todo.setdefault(p["episode"]["id"], {})[p["step"]] = p
    recorder, count = Recorder(policy, sites), len(points) - sum(len(steps) for steps in todo.values())

    def at(env, obs: dict[str, Any], point: dict[str, Any], snapshot, _state) -> None:
        nonlocal count
        e, t = point["episode"], point["step"]
        arrays, rescued = recorder.record(env, obs, e, point["kind"], snapshot)
        store.append(arrays, point_row(e, point["split"], t, point["kind"], rescued, obs["instruction"]))
        count += 1
        if progress is not None:
            progress(count, len(points))

    replay_points(dataset, policy, todo, at)
    return recovery_summary(store.episodes)


def recovery_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Points per split and kind; the expert's success from failing points, per family."""
    out: dict[str, Any] = {}
    for split in sorted({r["split"] for r in rows}):
        mine = [r for r in rows if r["split"] == split]
        failing = [r for r in mine if r["kind"] == "failing"]
        out[split] = {
            "failing": len(failing),
            "safe": sum(r["kind"] == "safe" for r in mine),
            "episodes_failed": len({r["episode"] for r in failing}),
            "expert_success_from_failing": {
                f: float(np.mean([r["expert_success"] for r in failing if r["family"] == f]))
                for f in sorted({r["family"] for r in failing})
            },
        }
    return out
