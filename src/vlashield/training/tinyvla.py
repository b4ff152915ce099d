"""Behaviour cloning of TinyVLA on scripted-expert demonstrations (flow matching over action chunks).

A run folder holds ``config.json`` (TrainConfig), ``train_log.csv`` and ``checkpoint/`` (the shared loop's,
:mod:`vlashield.training.loop`); rerunning the same command resumes from it. ``final/`` is the policy folder
(``TinyVLAPolicy.from_pretrained``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vlashield.config import config_from_dict, config_to_dict
from vlashield.io import write_json
from vlashield.policies.tinyvla.configuration_tinyvla import TinyVLAConfig
from vlashield.policies.tinyvla.modeling_tinyvla import TinyVLA
from vlashield.policies.tinyvla.policy_tinyvla import TinyVLAPolicy
from vlashield.policies.tinyvla.processor_tinyvla import TinyVLAProcessor
from vlashield.training.demos import DemoArrays, load_demos
from vlashield.training.loop import CloneConfig, run_steps

__all__ = ["TrainConfig", "demo_tokens", "train"]


@dataclass
class TrainConfig(CloneConfig):
    """TinyVLA's run: the shared fields (``init``: a TinyVLA folder, state statistics too) and these."""

    noise_samples: int = 2  # (noise, t) draws per observation, sharing one prefix pass
    policy: TinyVLAConfig = field(default_factory=TinyVLAConfig)


def demo_tokens(data: DemoArrays, processor: TinyVLAProcessor) -> np.ndarray:
    """(N, max_text_tokens) int64: each demonstration step's instruction in TinyVLA's vocabulary."""
    known = {text: processor.tokenize(text) for text in set(data.instructions)}
    return np.array([known[text] for text in data.instructions], dtype=np.int64)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """DrQ-style augmentation: replicate-pad (B, C, 3, H, W) by ``pad`` px, crop back at random offsets."""
    if pad == 0:
        return images
    b, c, ch, h, w = images.shape
    flat = torch.nn.functional.pad(images.flatten(0, 1), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b * c, 2), generator=generator).tolist()
    out = torch.stack([flat[i, :, y : y + h, x : x + w] for i, (y, x) in enumerate(offsets)])
    return out.reshape(b, c, ch, h, w)


def train(
    cfg: TrainConfig, run_dir: str | Path, progress: Callable[[int, float], None] | None = None
) -> Path:
    """Train (or resume) into ``run_dir``; returns the folder of the final policy."""
    run = Path(run_dir)
    config_path = run / "config.json"
    if config_path.exists():  # resuming: the saved config, with its fitted state statistics, wins
        cfg = config_from_dict(TrainConfig, json.loads(config_path.read_text()))
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    initial = TinyVLAPolicy.from_pretrained(cfg.init) if cfg.init else None
    if initial is not None and not config_path.exists():
        cfg = dataclasses.replace(cfg, policy=initial.config)
    data = load_demos(cfg.data, cfg.policy.cameras, cfg.policy.chunk_size)
    if not config_path.exists() and initial is None:
        mean, std = data.states.mean(0), data.states.std(0) + 1e-3
        cfg = dataclasses.replace(
            cfg,
            policy=dataclasses.replace(
                cfg.policy, state_mean=tuple(map(float, mean)), state_std=tuple(map(float, std))
            ),
        )
    if not config_path.exists():
        write_json(config_path, config_to_dict(cfg))
    model = TinyVLA(cfg.policy).train()
    if initial is not None:  # a checkpoint of the run, if any, replaces these weights
        model.load_state_dict(initial.model.state_dict())
    processor = TinyVLAProcessor(cfg.policy)
    tokens = demo_tokens(data, processor)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n = len(data.states)

    def loss_of(gen: torch.Generator) -> torch.Tensor:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).numpy()
        batch = {
            "images": random_shift(processor.images(data.images[idx]), cfg.shift_pad, gen),
            "state": processor.state(data.states[idx]),
            "tokens": torch.from_numpy(tokens[idx]),
            "actions": torch.from_numpy(data.chunks[idx]),
        }
        return model.loss(batch, cfg.noise_samples)

    gen = torch.Generator().manual_seed(cfg.seed)
    run_steps(run, model, opt, gen, cfg, loss_of, progress, keep=TinyVLAPolicy(model).save_pretrained)
    final = run / "final"
    TinyVLAPolicy(model).save_pretrained(final)
    return final
