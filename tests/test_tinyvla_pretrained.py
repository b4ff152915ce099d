"""The shipped TinyVLA weights load, act, and roll out deterministically."""

import json

import numpy as np
import pytest

from vlashield.envs import EnvConfig, MetaWorldTaskEnv, PerturbedEnv, make_variant
from vlashield.policies.tinyvla import PRETRAINED_DIR, TinyVLAPolicy
from vlashield.rollout.episode import run_episode


@pytest.fixture(scope="module")
def shipped():
    return TinyVLAPolicy.from_pretrained(PRETRAINED_DIR)


def test_shipped_weights_are_small_and_documented(shipped):
    assert (PRETRAINED_DIR / "model.safetensors").stat().st_size < 20e6
    card = (PRETRAINED_DIR / "MODEL_CARD.md").read_text()
    assert "success" in card.lower() and shipped.fingerprint() in card
    assert (
        json.loads((PRETRAINED_DIR / "config.json").read_text())["expert_layers"]
        == shipped.config.expert_layers
    )


def test_shipped_policy_acts_deterministically(shipped):
    cfg = shipped.config
    env = PerturbedEnv(
        MetaWorldTaskEnv(
            EnvConfig(task="button-press", cameras=cfg.cameras, image_size=cfg.image_size, max_steps=24)
        ),
        make_variant("action_noise/continuous"),
    )
    first = run_episode(env, shipped, seed=123)
    second = run_episode(env, shipped, seed=123)
    env.env.close()
    np.testing.assert_array_equal(first.actions, second.actions)
    assert np.abs(first.actions).max() <= 1.0 and first.actions.std() > 0.01
    hand_travel = np.linalg.norm(first.states[-1, :3] - first.states[0, :3])
    assert hand_travel > 0.02  # it moves towards the task rather than sitting still
