"""A rollout dataset with planted signal and no simulation, for tests and for benchmarks that need a
Phase 1/2 run of a policy too large to collect with here (benchmarks/smolvla_overhead.py).

Episodes alternate success / failure (stall or drop, by turns); failed episodes' activations drift along
one random direction from t_f - 40 on (more in later sites, more for drops), so risk is learnable but
noisy. Failed episodes take their perturbation family from ``families`` by turns (successful ones are
nominal); those of a vision-upstream family are offset along a second direction at ``vision.*`` sites
only, so the failure domain is readable there and not at expert sites (the router's test). Activations
are float16 (D,) per site and step, as collection stores them; the dataset is split 50 / 25 / 25 %.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vlashield.config import config_to_dict
from vlashield.envs.perturbations import FAMILIES, VISION_UPSTREAM
from vlashield.io import atomic_write_text
from vlashield.rollout.collect import DATASET_SCHEMA, SHARD_SCHEMA, CollectConfig
from vlashield.rollout.dataset import RolloutDataset
from vlashield.rollout.labels import EpisodeOutcome, FailureType, step_labels
from vlashield.rollout.store import EpisodeStore

__all__ = ["write_synthetic_rollouts"]


def write_synthetic_rollouts(
    path: str | Path,
    n_episodes: int = 60,
    sites: tuple[str, ...] = ("expert.layer.1", "expert.layer.5"),
    width: int = 12,
    seed: int = 0,
    first_seed: int = 0,
    policy_fingerprint: str = "synthetic00000000",
    families: tuple[str, ...] = ("nominal",),
) -> RolloutDataset:
    """A split rollout dataset with planted signal and no simulation (module doc)."""
    path = Path(path)
    rng = np.random.default_rng(seed)
    cfg = config_to_dict(CollectConfig(tasks=("push",)))
    store = EpisodeStore(path / "shards" / "shard-000", SHARD_SCHEMA, cfg)
    direction = rng.normal(size=width)
    # its own stream, so the other draws stay those of earlier versions; norm ~3 against unit noise
    upstream = 3.0 * np.random.default_rng([seed, 1]).normal(size=width) / np.sqrt(width)
    for i in range(n_episodes):
        failed = i % 2 == 1
        family = families[(i // 2) % len(families)] if failed else "nominal"
        ftype = (FailureType.STALL, FailureType.DROP)[(i // 2) % 2] if failed else FailureType.NONE
        length = 120 if failed else int(rng.integers(50, 90))
        t_f = int(rng.integers(60, 110)) if failed else None
        outcome = EpisodeOutcome(
            not failed, ftype, t_f, "drop" if failed else "none", "failure" if failed else "success"
        )
        labels = step_labels(outcome, length, horizon=30)
        t = np.arange(length)
        drift = np.clip((t - (t_f - 40)) / 40, 0, 1.5) if t_f is not None else np.zeros(length)
        if ftype is FailureType.DROP:
            drift = drift * 1.3
        steps = {
            f"act.{s}": (rng.normal(size=(length, width)) + (k + 1) * drift[:, None] * direction).astype(
                np.float16
            )
            for k, s in enumerate(sites)
        }
        if FAMILIES[family].stage == VISION_UPSTREAM:
            for s in sites:
                if s.startswith("vision."):
                    steps[f"act.{s}"] = (steps[f"act.{s}"] + upstream).astype(np.float16)
        steps |= {"step": t.astype(np.int32), **labels}
        row = {
            "task": "push",
            "variant": family if family == "nominal" else f"{family}/continuous",
            "family": family,
            "seed": first_seed + i,
            "instruction": "push",
            "success": not failed,
            "failure_type": ftype.value,
            "t_f": -1 if t_f is None else t_f,
            "t_f_rule": "synthetic",
            "behaviour": outcome.behaviour,
            "length": length,
        }
        store.append(steps, row)
    manifest = {
        "schema": DATASET_SCHEMA,
        "version": 1,
        "config": cfg,
        "policy_fingerprint": policy_fingerprint,
        "sites": {s: width for s in sites},
    }
    atomic_write_text(path / "dataset.json", json.dumps(manifest))
    ds = RolloutDataset(path)
    ds.split((0.5, 0.25, 0.25), seed=0)
    return ds
