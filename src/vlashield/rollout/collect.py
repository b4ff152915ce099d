"""Rollout collection with activation capture: the paper's Phase 1-2 dataset on the embedded benchmark.

Every episode is one (task, variant, seed) triple, and a seed fixes the layout. With ``layouts="distinct"``
(the presets) every episode of a task has a seed of its own: variant v gets ``variants[v]`` consecutive
seeds after those of the variants before it, so a task has as many layouts as episodes. With
``layouts="matched"`` variant v gets seeds ``seed, seed+1, ...``: the same layouts for every variant, so
nominal and perturbed episodes come in matched sets. Splits keep a layout in one split either way
(:meth:`RolloutDataset.split` groups by (task, seed)). Episodes are independent and run as Ray tasks on
actors (one torch thread each), locally by default or on a cluster (``ray_address``); ``workers=0`` runs
in-process.

Each actor writes its own shard, ``DIR/shards/shard-<i>/`` (an :class:`EpisodeStore`), so there is no
central writer; the driver only receives one summary row per episode. On a cluster DIR must be on a
filesystem all nodes see. A restarted run reads the committed episodes of every shard and runs only the
rest: finished episodes are kept exactly once, unfinished ones are redone.

Per step (schema ``vlashield.rollouts`` v1, docs/datasets.md): ``act.<site>`` (T, D) float16 (the pooled
activations of the chunk that produced the step's action), ``new_chunk``, ``action``, ``executed_action``,
``state``, ``perturbed``, ``y``, ``ttf``, ``failure_type``, ``behaviour``, ``step`` and, if asked,
``image.<camera>``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlashield import seeds
from vlashield.config import config_to_dict
from vlashield.envs.perturbations import TABLE1_VARIANTS, VARIANTS
from vlashield.envs.tasks import DEFAULT_TASKS, canonical_task, task_liftable
from vlashield.io import write_json
from vlashield.rollout.labels import LabelConfig
from vlashield.rollout.pool import map_on_workers
from vlashield.rollout.store import EpisodeStore, StoreError, read_json

__all__ = ["PRESETS", "CollectConfig", "collect"]

DATASET_SCHEMA = "vlashield.rollouts"
CHUNK_NOISE = "seed-step"  # the policy's chunk noise is keyed on (episode seed, step): episodes replay
SHARD_SCHEMA = "vlashield.rollouts.shard"


def _mix(nominal: int, each: int) -> dict[str, int]:
    return {name: (nominal if name == "nominal" else each) for name in TABLE1_VARIANTS}


@dataclass
class CollectConfig:
    """What to collect. ``variants`` maps a variant name to episodes per task."""

    policy: str = "pretrained"  # a TinyVLA folder, or "pretrained" for the shipped weights
    tasks: tuple[str, ...] = DEFAULT_TASKS
    variants: dict[str, int] = field(default_factory=lambda: _mix(nominal=8, each=4))
    seed: int = seeds.COLLECT.first
    layouts: str = "distinct"  # "distinct": one layout (seed) per episode; "matched": shared by variants
    sites: tuple[str, ...] = ()  # () = the policy's default capture sites
    read_step: int | str = "mean"  # which denoising step's activations (see policies.sites)
    keep_images: bool = False  # images dominate size: keep them only for videos
    activation_dtype: str = "float16"
    labels: LabelConfig = field(default_factory=LabelConfig)

    def validate(self) -> None:
        for task in self.tasks:
            canonical_task(task)  # a Meta-World or LIBERO task name, or a ValueError naming the valid ones
        unknown = sorted(set(self.variants) - set(VARIANTS))
        if unknown:
            raise ValueError(f"unknown variants {unknown}; valid: {list(VARIANTS)}")
        if any(n < 0 for n in self.variants.values()):
            raise ValueError("episode counts per variant must be >= 0")
        if self.layouts not in ("distinct", "matched"):
            raise ValueError(f"layouts must be 'distinct' or 'matched', got {self.layouts!r}")
        if self.activation_dtype not in ("float16", "float32"):
            raise ValueError(f"activation_dtype must be float16 or float32, got {self.activation_dtype!r}")

    def episodes(self) -> list[tuple[str, str, int]]:
        """Every (task, variant, seed) of the collection, in a fixed order (seeds: module doc)."""
        out = []
        for task in self.tasks:
            first = self.seed
            for variant, n in self.variants.items():
                out += [(task, variant, first + i) for i in range(n)]
                if self.layouts == "distinct":
                    first += n
        return out


PRESETS: dict[str, CollectConfig] = {
    # seconds: two tasks, nominal and one windowed variant, for tests and CI
    "smoke": CollectConfig(
        tasks=("button-press", "pick-place"), variants={"nominal": 1, "action_noise/intermittent50": 1}
    ),
    # the main job: 52 episodes per task (8 nominal + 4 of each of the 11 variants), split 180 / 40 / 40, so
    # that the test split holds enough failures to set a gate threshold and measure calibration
    # (docs/datasets.md)
    "quick": CollectConfig(),
    # the headline figures (benchmarks/risk_quality.py): 158 episodes per task (4 nominal + 14 of each
    # variant), 790 layouts from their own seed block; split 45 / 20 / 35 % for >= 150 test episodes
    "eval": CollectConfig(variants=_mix(nominal=4, each=14), seed=seeds.COLLECT_EVAL.first),
    # vision-encoder sites beside the expert ones (conceptors, corrections and the rescue test at the
    # vision encoder), the continuous families weighted to the vision-upstream ones: 30 episodes per task
    # (benchmarks/vision_sites.py)
    "vision": CollectConfig(
        variants={
            "nominal": 6,
            "action_noise/continuous": 4,
            "image_blur/continuous": 10,
            "camera_shift/continuous": 10,
        },
        seed=seeds.COLLECT_VISION.first,
        sites=(*(f"expert.layer.{k}" for k in (3, 4, 5, 8, 9, 10)), "vision.layer.1", "vision.out"),
    ),
    # the paper's scale, ~5,000 episodes (100 nominal + 82 of each variant per task), for a cluster
    "paper": CollectConfig(variants=_mix(nominal=100, each=82)),
}


class EpisodeCollector:
    """Runs and labels episodes with capture, writing them to one shard. One per worker process."""

    def __init__(self, cfg: CollectConfig, shard_dir: str | Path, append: bool = False):
        import torch

        from vlashield.policies.factory import load_policy
        from vlashield.rollout.episode import EpisodeEnvs
        from vlashield.rollout.replay import replayer_for

        torch.set_num_threads(1)
        self.cfg = cfg
        self.policy = load_policy(cfg.policy)
        self.sites = list(cfg.sites) or self.policy.capture_sites
        self.store = EpisodeStore(shard_dir, SHARD_SCHEMA, config_to_dict(cfg), allow_config_change=append)
        self._envs = EpisodeEnvs(self.policy)
        self._replayers = {task: replayer_for(task) for task in cfg.tasks}

    def run(self, task: str, variant: str, seed: int) -> dict[str, Any]:
        """Collect, label and commit one episode; returns its episode row."""
        from vlashield.rollout.episode import run_episode
        from vlashield.rollout.replay import label_trajectory

        started = time.time()
        env = self._envs(task, variant)
        acts: dict[str, list[np.ndarray]] = {site: [] for site in self.sites}
        fresh: list[bool] = []
        with self.policy.read(self.sites, self.cfg.read_step) as capture:

            def record(t: int, obs: dict, action: np.ndarray) -> None:
                latest = capture.latest()
                for site in self.sites:
                    acts[site].append(latest[site][0].numpy())
                fresh.append(self.policy.new_chunk)

            traj = run_episode(
                env, self.policy, seed, keep_images=self.cfg.keep_images, keep_snapshots=True, on_step=record
            )
        outcome, labels = label_trajectory(
            traj, self.cfg.labels, liftable=task_liftable(task), replayer=self._replayers[task]
        )
        dtype = np.dtype(self.cfg.activation_dtype)
        steps = {f"act.{site}": np.stack(v).astype(dtype) for site, v in acts.items()}
        if not all(np.isfinite(a).all() for a in steps.values()):
            raise FloatingPointError(f"non-finite activations in {task} {variant} seed {seed}")
        steps |= {f"image.{cam}": frames for cam, frames in traj.images.items()}
        steps |= {
            "new_chunk": np.array(fresh, dtype=bool),
            "action": traj.actions.astype(np.float32),
            "executed_action": traj.executed_actions.astype(np.float32),
            "state": traj.states.astype(np.float32),
            "perturbed": traj.perturbed,
            "step": np.arange(traj.length, dtype=np.int32),
            **labels,
        }
        family = VARIANTS[variant].family
        row = {
            "task": task,
            "variant": variant,
            "family": family,
            "seed": seed,
            "instruction": traj.instruction,
            "success": outcome.success,
            "failure_type": outcome.failure_type.value,
            "t_f": -1 if outcome.t_f is None else outcome.t_f,
            "t_f_rule": outcome.t_f_rule,
            "behaviour": outcome.behaviour,
            "length": traj.length,
        }
        self.store.append(steps, row)
        return {**row, "shard": self.store.path.name, "started_at": started, "finished_at": time.time()}


def open_shards(out: Path) -> list[EpisodeStore]:
    """The dataset's shards, read-only, in name order."""
    return [EpisodeStore(p, SHARD_SCHEMA, readonly=True) for p in sorted((out / "shards").glob("shard-*"))]


def _committed(out: Path) -> set[tuple[str, str, int]]:
    return {(r["task"], r["variant"], int(r["seed"])) for shard in open_shards(out) for r in shard.episodes}


def _check_manifest(
    out: Path, cfg: CollectConfig, fingerprint: str, sites: dict[str, int], append: bool
) -> None:
    manifest = {
        "schema": DATASET_SCHEMA,
        "version": 1,
        "config": config_to_dict(cfg),
        "policy_fingerprint": fingerprint,
        "sites": sites,
        "chunk_noise": CHUNK_NOISE,
    }
    path = out / "dataset.json"
    if path.exists():
        old = read_json(path)
        if old.get("policy_fingerprint") != fingerprint and not append:
            raise StoreError(
                f"{out} was collected with another policy ({old.get('policy_fingerprint')}, this one "
                f"is {fingerprint}); use a new folder or --append deliberately"
            )
        if old.get("config") != manifest["config"] and not append:
            raise StoreError(f"{out} was collected with a different config; use a new folder or --append")
        if old.get("sites") != sites:
            raise StoreError(f"{out} holds sites {old.get('sites')}, this run captures {sites}")
        if not append:
            return
        manifest = {**old, "appended": [*old.get("appended", []), manifest["config"]]}
    write_json(path, manifest)


def collect(
    cfg: CollectConfig,
    out: str | Path,
    *,
    workers: int = 2,
    ray_address: str | None = None,
    append: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Collect every episode of ``cfg`` not yet in ``out``; returns the rows collected by this call."""
    cfg.validate()
    from vlashield.policies.factory import load_policy

    out = Path(out)
    policy = load_policy(cfg.policy)
    sites = list(cfg.sites) or policy.capture_sites
    _check_manifest(out, cfg, policy.fingerprint(), {s: policy.sites[s].width for s in sites}, append)
    done = _committed(out)  # read once: the shards' tables, not once per episode
    todo = [spec for spec in cfg.episodes() if spec not in done]
    return list(
        map_on_workers(
            EpisodeCollector,
            lambda i: (cfg, str(out / "shards" / f"shard-{i:03d}"), append),
            todo,
            workers=workers,
            ray_address=ray_address,
            progress=progress,
        )
    )
