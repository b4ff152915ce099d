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
