import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from vlashield.envs.metaworld_env import EnvConfig
from vlashield.policies.tinyvla import TinyVLAPolicy
from vlashield.training import tinyvla as T
from vlashield.training.demos import RecordConfig, record_demos

from .helpers import tiny_vla_config, train_killed_then_resumed

SMALL = tiny_vla_config()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "d"
    record_demos(
        RecordConfig(
            tasks=("button-press",), episodes_per_task=1, env=EnvConfig(cameras=("corner", "gripperPOV"))
        ),
        path,
    )
    return str(path)


def config(demos, steps):
    return T.TrainConfig(
        data=(demos,),
        steps=steps,
        batch_size=8,
        warmup_steps=2,
        checkpoint_every=2,
        log_every=5,
        threads=1,
        policy=SMALL,
    )


def test_demo_arrays_chunks_and_tokens(demos):
    from vlashield.policies.tinyvla.processor_tinyvla import TinyVLAProcessor
    from vlashield.training.demos import load_demos

    data = load_demos((demos,), SMALL.cameras, SMALL.chunk_size)
    n = len(data.states)
    assert data.images.shape == (n, 2, 96, 96, 3) and data.chunks.shape == (n, SMALL.chunk_size, 4)
    np.testing.assert_array_equal(data.chunks[1:, 0], data.chunks[:-1, 1])  # chunk t+1 starts one later
    np.testing.assert_array_equal(data.chunks[-1], np.repeat(data.chunks[-1, :1], SMALL.chunk_size, 0))
    tokens = T.demo_tokens(data, TinyVLAProcessor(SMALL))
    assert tokens.shape[0] == n and tokens[0, 0] > 1  # a known word, not pad/unk


def test_random_shift_moves_content_within_pad():
    g = torch.Generator().manual_seed(0)
    img = torch.zeros(1, 1, 3, 16, 16)
    img[..., 8, 8] = 1.0
    out = T.random_shift(img, 2, g)
    ys, xs = torch.nonzero(out[0, 0, 0], as_tuple=True)
    assert out.shape == img.shape and len(ys) == 1 and abs(ys.item() - 8) <= 2 and abs(xs.item() - 8) <= 2


def test_training_lowers_loss_and_saves_a_policy(demos, tmp_path):
    final = T.train(config(demos, 30), tmp_path / "run")
    losses = np.loadtxt(tmp_path / "run" / "train_log.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1]
    assert losses[-1] < losses[0]
    policy = TinyVLAPolicy.from_pretrained(final)
    assert policy.config.state_std != SMALL.state_std  # fitted on the demonstrations


def test_resume_after_crash_matches_uninterrupted(demos, tmp_path, monkeypatch):
    T.train(config(demos, 6), tmp_path / "straight")
    train_killed_then_resumed(monkeypatch, lambda: T.train(config(demos, 6), tmp_path / "resumed"), 4)
    a = load_file(str(tmp_path / "straight" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "final" / "model.safetensors"))
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_fine_tuning_starts_from_the_given_policy(demos, tmp_path):
    import dataclasses

    first = T.train(config(demos, 4), tmp_path / "first")
    start = TinyVLAPolicy.from_pretrained(first)
    cfg = dataclasses.replace(config(demos, 0), init=str(first))
    tuned = TinyVLAPolicy.from_pretrained(T.train(cfg, tmp_path / "tuned"))  # 0 steps: the weights as given
    assert tuned.config == start.config  # state statistics come from the initial policy, not refitted
    for key, value in start.model.state_dict().items():
        torch.testing.assert_close(tuned.model.state_dict()[key], value, rtol=0, atol=0)
