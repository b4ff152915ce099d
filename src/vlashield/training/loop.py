"""The behaviour-cloning loop every policy trainer shares: AdamW steps on a warm-up + cosine schedule,
gradients clipped at norm 1, a smoothed loss logged to ``train_log.csv`` (step, loss, lr, seconds), and a
checkpoint rewritten atomically every ``checkpoint_every`` steps so that rerunning resumes exactly.

``RUN/checkpoint/`` holds ``model.safetensors``, ``optimizer.safetensors`` (the optimiser's tensors, keyed
``<param index>.<name>``) and ``trainer.json`` (the step, the param groups and both random generators'
states). A trainer (its config a :class:`CloneConfig`) builds its model, optimiser and batches, then hands one
loss per step to :func:`run_steps`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import nn

from vlashield.config import save_tensors
from vlashield.io import atomic_write_text

__all__ = ["CloneConfig", "cosine_lr", "load_checkpoint", "run_steps", "save_checkpoint"]


@dataclass
class CloneConfig:
    """What every behaviour-cloning run shares: its data, the schedule (``steps`` AdamW steps at peak
    ``lr`` after ``warmup_steps``, then a cosine decay), its checkpoints and threads. Each policy's trainer
    subclasses it with its own defaults and fields."""

    data: tuple[str, ...] = ()  # demonstration store folders
    steps: int = 7_000
    batch_size: int = 64
    lr: float = 5e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    shift_pad: int = 4  # random-shift augmentation: pad by this many pixels, crop back at random (0: none)
    seed: int = 0
    checkpoint_every: int = 500
    keep_every: int = 0  # also keep the policy every this many steps, RUN/step_NNNNNN/ (0: only final/)
    log_every: int = 50  # steps between rows of train_log.csv (smoothed loss)
    threads: int = 2
    init: str = ""  # a policy folder to fine-tune from: its weights and its config


def cosine_lr(step: int, cfg: CloneConfig) -> float:
    """Linear warm-up to ``lr``, then a cosine decay to 0 at ``steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def save_checkpoint(run: Path, model: nn.Module, opt: torch.optim.Optimizer, step: int, gen: torch.Generator):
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


def load_checkpoint(run: Path, model: nn.Module, opt: torch.optim.Optimizer, gen: torch.Generator) -> int:
    """Load ``run``'s checkpoint into ``model``, ``opt`` and ``gen``; its step (0 where there is none)."""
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


def run_steps(
    run: Path,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    cfg: CloneConfig,
    loss_of: Callable[[torch.Generator], torch.Tensor],
    progress: Callable[[int, float], None] | None = None,
    keep: Callable[[Path], None] | None = None,
) -> None:
    """Train ``model`` from ``run``'s checkpoint (or from its current weights) to ``cfg.steps``:
    ``loss_of(gen)`` draws one batch with ``gen`` and returns its loss; ``keep(folder)`` saves the
    policy into ``run/step_NNNNNN`` every ``cfg.keep_every`` steps (a learning curve's checkpoints,
    each a policy folder; one a killed run had not reached is written when the resumed run gets there)."""
    step = load_checkpoint(run, model, opt, gen)
    log = run / "train_log.csv"
    if step == 0:
        atomic_write_text(log, "step,loss,lr,seconds\n")
    model.train()
    start, running = time.time(), None
    while step < cfg.steps:
        for group in opt.param_groups:
            group["lr"] = cosine_lr(step, cfg)
        loss = loss_of(gen)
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
                f.write(f"{step},{running:.5f},{cosine_lr(step, cfg):.6g},{time.time() - start:.1f}\n")
        if keep is not None and cfg.keep_every and step % cfg.keep_every == 0:
            model.eval()
            keep(run / f"step_{step:06d}")
            model.train()
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save_checkpoint(run, model, opt, step, gen)
    model.eval().requires_grad_(False)
