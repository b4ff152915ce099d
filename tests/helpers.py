"""Helpers the test modules share (fixtures live in conftest.py)."""

from pathlib import Path

import numpy as np

from vlashield.policies.tinyvla import TinyVLAConfig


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


def build_wheel(dest):
    """Build the project's wheel (no dependencies, no isolated build env) into ``dest``; its path."""
    import subprocess
    import sys

    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(dest),
        ".",
    ]
    subprocess.run(cmd, check=True, cwd=Path(__file__).parents[1])
    (wheel,) = Path(dest).glob("vla_shield-*.whl")
    return wheel


def textured_scene(seed: int, coarse_sigma: float, fine_weight: float):
    """(96, 96, 3) uint8 with detail at several scales (a smoothed random field of ``coarse_sigma`` px plus
    fine noise of ``fine_weight`` grey levels), levels kept within about 40-215: a camera's nominal view."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    coarse = gaussian_filter(rng.uniform(0, 1, (96, 96, 3)), (coarse_sigma, coarse_sigma, 0))
    fine = gaussian_filter(rng.uniform(-1, 1, (96, 96, 3)), (0.8, 0.8, 0))
    image = (coarse - coarse.min()) / np.ptp(coarse) * 135 + 40 + fine_weight * fine
    return np.clip(image, 0, 255).round().astype(np.uint8)


def train_killed_then_resumed(monkeypatch, train, kill_after: int):
    """Run ``train()`` killed right after its step-``kill_after`` checkpoint, then again to its end (the
    shared loop's resume); returns the second call's result."""
    import pytest

    from vlashield.training import loop

    real_save = loop.save_checkpoint

    def killed(run, model, opt, step, gen):
        real_save(run, model, opt, step, gen)
        if step == kill_after:
            raise KeyboardInterrupt("killed")

    monkeypatch.setattr(loop, "save_checkpoint", killed)
    with pytest.raises(KeyboardInterrupt):
        train()
    monkeypatch.setattr(loop, "save_checkpoint", real_save)
    return train()
