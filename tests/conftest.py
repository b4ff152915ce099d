import numpy as np
import pytest

import vlashield.envs as E
from vlashield.policies.tinyvla import TinyVLA, TinyVLAConfig, TinyVLAPolicy


def tiny_vla_config() -> TinyVLAConfig:
    """A TinyVLA small enough for tests: same structure (8 expert layers, 6 capture sites), tiny widths."""
    return TinyVLAConfig(
        width=32,
        expert_width=32,
        heads=2,
        vision_channels=(8, 16, 32),
        expert_layers=8,
        capture_layers=(1, 2, 3, 5, 6, 7),
        num_steps=3,
        vlm_layers=1,
        vision_layers=1,
    )


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory):
    """A randomly initialised tiny TinyVLA saved as a policy folder; returns its path as a string."""
    import torch

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("policy") / "tiny"
    TinyVLAPolicy(TinyVLA(tiny_vla_config())).save_pretrained(path)
    return str(path)


@pytest.fixture
def make_env():
    """Factory for small, closed-after-test environments: make_env(task, variant=None, **cfg)."""
    made = []

    def factory(task="push", variant=None, strength=None, **cfg):
        cfg.setdefault("image_size", 48)
        env = E.MetaWorldTaskEnv(E.EnvConfig(task=task, **cfg))
        made.append(env)
        return E.PerturbedEnv(env, E.make_variant(variant or "nominal", strength))

    yield factory
    for env in made:
        env.close()


def rendered(obs):
    """The observation with its lazily rendered images materialised (safe to keep past the next step)."""
    return {**obs, "images": dict(obs["images"])}


def rollout_actions(env, seed, actions):
    """Apply a fixed action sequence; returns the last obs and per-step (obs, info), images rendered."""
    obs, _ = env.reset(seed)
    out = []
    for a in actions:
        obs, _, _, _, info = env.step(np.asarray(a, dtype=np.float64))
        out.append((rendered(obs), info))
    return rendered(obs), out


def write_synthetic_rollouts(
    path, n_episodes=60, sites=("expert.layer.1", "expert.layer.5"), width=12, seed=0, first_seed=0
):
    """A split rollout dataset with planted signal and no simulation: failed episodes' activations drift
    along one direction from t_f - 40 on (stronger in the later site), so risk is learnable but noisy."""
    import json

    from vlashield.config import config_to_dict
    from vlashield.rollout.collect import DATASET_SCHEMA, SHARD_SCHEMA, CollectConfig
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.rollout.labels import EpisodeOutcome, FailureType, step_labels
    from vlashield.rollout.store import EpisodeStore

    rng = np.random.default_rng(seed)
    cfg = config_to_dict(CollectConfig(tasks=("push",)))
    store = EpisodeStore(path / "shards" / "shard-000", SHARD_SCHEMA, cfg)
    direction = rng.normal(size=width)
    for i in range(n_episodes):
        failed = i % 2 == 1
        ftype = (FailureType.STALL, FailureType.DROP)[(i // 2) % 2] if failed else FailureType.NONE
        length = 120 if failed else int(rng.integers(50, 90))
        t_f = int(rng.integers(60, 110)) if failed else None
        outcome = EpisodeOutcome(
            not failed, ftype, t_f, "drop" if failed else "none", "failure" if failed else "success"
        )
        labels = step_labels(outcome, length, horizon=30)
        t = np.arange(length)
        drift = np.clip((t - (t_f - 40)) / 40, 0, 1.5) if failed else np.zeros(length)
        if ftype is FailureType.DROP:
            drift = drift * 1.3
        steps = {
            f"act.{s}": (rng.normal(size=(length, width)) + (k + 1) * drift[:, None] * direction).astype(
                np.float16
            )
            for k, s in enumerate(sites)
        }
        steps |= {"step": t.astype(np.int32), **labels}
        row = {
            "task": "push",
            "variant": "nominal",
            "family": "nominal",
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
        "policy_fingerprint": "synthetic00000000",
        "sites": {s: width for s in sites},
    }
    (path / "dataset.json").write_text(json.dumps(manifest))
    ds = RolloutDataset(path)
    ds.split((0.5, 0.25, 0.25), seed=0)
    return ds
