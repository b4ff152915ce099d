"""Behaviour cloning of TinyVLA on scripted-expert demonstrations (flow matching over action chunks).

A run folder holds ``config.json`` (TrainConfig), ``train_log.csv`` (step, loss, lr), and ``checkpoint/``
(model + optimizer safetensors, trainer state JSON), rewritten atomically every ``checkpoint_every``
steps; rerunning the same command resumes from it. ``final/`` is the policy folder
(``TinyVLAPolicy.from_pretrained``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from vlashield.config import config_from_dict, config_to_dict, save_tensors
from vlashield.io import atomic_write_text, write_json
from vlashield.policies.tinyvla.configuration_tinyvla import TinyVLAConfig
from vlashield.policies.tinyvla.modeling_tinyvla import TinyVLA
from vlashield.policies.tinyvla.policy_tinyvla import TinyVLAPolicy
from vlashield.policies.tinyvla.processor_tinyvla import TinyVLAProcessor
from vlashield.training.demos import DemoArrays, load_demos

__all__ = ["TrainConfig", "demo_tokens", "train"]


@dataclass
class TrainConfig:
    data: tuple[str, ...] = ()  # demonstration store folders
    steps: int = 7_000
    batch_size: int = 64
    lr: float = 5e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    noise_samples: int = 2  # (noise, t) draws per observation, sharing one prefix pass
    shift_pad: int = 4  # random-shift augmentation: pad by this many pixels, crop back at random
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 50  # steps between rows of train_log.csv (smoothed loss)
    threads: int = 2
    init: str = ""  # a TinyVLA folder to fine-tune from: its weights and its config (state statistics too)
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


def _lr(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _save_checkpoint(run: Path, model: TinyVLA, opt: torch.optim.Optimizer, step: int, gen: torch.Generator):
    ckpt = run / "checkpoint"
    ckpt.mkdir(parents=True, exist_ok=True)
    opt_state = opt.state_dict()
    tensors = {
        f"{i}.{k}": v for i, s in opt_state["state"].items() for k, v in s.items() if torch.is_tensor(v)
    }
    for name, data in (("model", model.state_dict()), ("optimizer", tensors)):
        save_tensors(ckpt / f"{name}.safetensors", data)
    trainer = {
        "step": step,
        "param_groups": opt_state["param_groups"],
        "generator": gen.get_state().tolist(),
        "torch_rng": torch.get_rng_state().tolist(),
    }
    atomic_write_text(ckpt / "trainer.json", json.dumps(trainer))


def _load_checkpoint(run: Path, model: TinyVLA, opt: torch.optim.Optimizer, gen: torch.Generator) -> int:
    ckpt = run / "checkpoint"
    if not (ckpt / "trainer.json").exists():
        return 0
    trainer = json.loads((ckpt / "trainer.json").read_text())
    model.load_state_dict(load_file(str(ckpt / "model.safetensors")))
    flat = load_file(str(ckpt / "optimizer.safetensors"))
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in flat.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": trainer["param_groups"]})
    gen.set_state(torch.tensor(trainer["generator"], dtype=torch.uint8))
    torch.set_rng_state(torch.tensor(trainer["torch_rng"], dtype=torch.uint8))
    return int(trainer["step"])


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
    processor = TinyVLAProcessor(cfg.policy)
    tokens = demo_tokens(data, processor)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    step = _load_checkpoint(run, model, opt, gen)
    if step == 0 and initial is not None:
        model.load_state_dict(initial.model.state_dict())
    log = run / "train_log.csv"
    if step == 0:
        atomic_write_text(log, "step,loss,lr,seconds\n")
    n = len(data.states)
    start, running = time.time(), None
    while step < cfg.steps:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).numpy()
        batch = {
            "images": random_shift(processor.images(data.images[idx]), cfg.shift_pad, gen),
            "state": processor.state(data.states[idx]),
            "tokens": torch.from_numpy(tokens[idx]),
            "actions": torch.from_numpy(data.chunks[idx]),
        }
        for group in opt.param_groups:
            group["lr"] = _lr(step, cfg)
        loss = model.loss(batch, cfg.noise_samples)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if progress is not None:
            progress(step, running)
        if step % cfg.log_every == 0:
            with log.open("a") as f:
                f.write(f"{step},{running:.5f},{_lr(step, cfg):.6g},{time.time() - start:.1f}\n")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _save_checkpoint(run, model, opt, step, gen)
    model.eval().requires_grad_(False)
    final = run / "final"
    TinyVLAPolicy(model).save_pretrained(final)
    return final
