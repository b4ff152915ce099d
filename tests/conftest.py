import numpy as np
import pytest

import vlashield.envs as E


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
