"""Behaviour cloning of LeRobot's ``SmolVLAPolicy`` on vla-shield's scripted demonstrations, with
LeRobot's own flow-matching loss (``SmolVLAPolicy.forward``) on the shared loop
(:mod:`vlashield.training.loop`: resumable, logged, checkpointed).

``vla-shield demos record`` stores become SmolVLA batches through the adapter's own preprocessor, cameras
in the policy's order, and every parameter trains with AdamW. A run folder holds ``config.json``
(:class:`SmolVLATrainConfig`), ``train_log.csv``, ``checkpoint/`` and ``final/`` (the checkpoint folder
``load_policy("smolvla:RUN/final")`` reads: LeRobot's policy files, both processors, the VLM's config and
tokenizer under ``final/vlm``). Without ``init`` the policy is built offline at ``policy``'s sizes (random
weights, :mod:`vlashield.policies.smolvla.offline`) with the demonstrations' cameras, state and action
sizes and action space, a tokenizer trained on their instructions too, and their state and action
statistics as the processors' normalisation; with ``init`` that checkpoint is fine-tuned.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vlashield.config import config_from_dict, config_to_dict
from vlashield.envs.actions import task_action_space
from vlashield.io import write_json
from vlashield.policies.smolvla.offline import TINY, OfflineSmolVLAConfig, offline_smolvla
from vlashield.policies.smolvla.policy_smolvla import feature_of_camera
from vlashield.training.demos import DemoArrays, demo_cameras, load_demos
from vlashield.training.loop import CloneConfig, run_steps
from vlashield.training.tinyvla import random_shift

__all__ = ["SmolVLATrainConfig", "train_smolvla"]


@dataclass
class SmolVLATrainConfig(CloneConfig):
    """SmolVLA's run: the shared fields (``init``: a SmolVLA checkpoint folder to fine-tune) with its own
    defaults, and these."""

    steps: int = 6_000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 200
    shift_pad: int = 0
    normalise: bool = True  # the demonstrations' state / action mean and std in the processors
    # the architecture built without ``init`` (cameras, state and action sizes, image size: the demos')
    policy: OfflineSmolVLAConfig = field(default_factory=lambda: TINY)


def demo_stats(data: DemoArrays) -> dict[str, dict[str, Any]]:
    """LeRobot's dataset statistics of the state and action features (std floored at 1e-3)."""
    actions = data.chunks[:, 0]
    return {
        key: {"mean": torch.from_numpy(x.mean(0)), "std": torch.from_numpy(x.std(0) + 1e-3)}
        for key, x in (("observation.state", data.states), ("action", actions))
    }


def _new_policy(cfg: SmolVLATrainConfig, data: DemoArrays, cameras: tuple[str, ...], folder: Path):
    """The offline SmolVLA of ``cfg.policy`` fitted to the demonstrations ``data`` (their ``cameras``,
    image, state and action sizes, instructions and statistics; module doc), its files in ``folder``."""
    spaces = {task_action_space(t).name for t in data.tasks}
    if len(spaces) != 1:
        raise ValueError(f"the demonstrations' tasks act in several action spaces: {sorted(spaces)}")
    arch = dataclasses.replace(
        cfg.policy,
        cameras=tuple(feature_of_camera(c) for c in cameras),
        image_size=data.images.shape[2],
        state_dim=data.states.shape[1],
        action_dim=data.chunks.shape[2],
        action_space=spaces.pop(),
    )
    stats = demo_stats(data) if cfg.normalise else None
    return offline_smolvla(arch, folder, instructions=tuple(sorted(set(data.instructions))), stats=stats)


def train_smolvla(
    cfg: SmolVLATrainConfig, run_dir: str | Path, progress: Callable[[int, float], None] | None = None
) -> Path:
    """Train (or resume) into ``run_dir``; returns the policy folder ``final/``."""
    from vlashield.policies.smolvla import SmolVLAAdapter

    run = Path(run_dir).resolve()
    config_path = run / "config.json"
    if config_path.exists():  # resuming: the saved config wins
        cfg = config_from_dict(SmolVLATrainConfig, json.loads(config_path.read_text()))
    else:
        write_json(config_path, config_to_dict(cfg))
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    final = run / "final"
    policy = None
    if cfg.init:
        policy = SmolVLAAdapter.from_pretrained(cfg.init, device="cpu")
    elif (final / "config.json").exists():  # built by an earlier call of this run: its tokenizer and stats
        policy = SmolVLAAdapter.from_pretrained(final, device="cpu")
    if policy is None:  # a new one, in the demonstrations' camera order
        cameras = demo_cameras(cfg.data)[0]
        data = load_demos(cfg.data, cameras, cfg.policy.chunk_size)
        policy = _new_policy(cfg, data, cameras, final)
        policy.save_pretrained(final)
    else:
        data = load_demos(cfg.data, tuple(policy.camera_of.values()), policy.chunk_shape[0])
    chunk_size, action_dim = policy.chunk_shape
    if data.chunks.shape[-1] != action_dim or data.states.shape[-1] != policy.state_dim:
        raise ValueError(
            f"the demonstrations have {data.states.shape[-1]}-d states and {data.chunks.shape[-1]}-d "
            f"actions; the policy takes {policy.state_dim} and {action_dim}"
        )
    if data.images.shape[2:4] != (policy.image_size, policy.image_size):
        raise ValueError(
            f"the demonstrations' images are {data.images.shape[2:4]}, the policy's {policy.image_size}"
        )
    model = policy.model
    model.requires_grad_(True)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n, features = len(data.states), list(policy.camera_of)

    def loss_of(gen: torch.Generator) -> torch.Tensor:
        idx = torch.randint(0, n, (cfg.batch_size,), generator=gen).numpy()
        images = data.images[idx]  # (B, C, H, W, 3)
        if cfg.shift_pad:
            chw = torch.from_numpy(images).movedim(-1, -3).float()
            images = random_shift(chw, cfg.shift_pad, gen).movedim(-3, -1).round().byte().numpy()
        frames = {key: images[:, i] for i, key in enumerate(features)}
        tasks = [data.instructions[i] for i in idx]
        batch = policy.preprocess_frames(frames, data.states[idx], tasks, data.chunks[idx])
        batch["action_is_pad"] = torch.zeros(cfg.batch_size, chunk_size, dtype=torch.bool)
        return model.forward(batch)[0]

    gen = torch.Generator().manual_seed(cfg.seed)

    def keep(folder: Path) -> None:  # a policy folder of its own: the VLM files beside the weights
        policy.save_pretrained(folder)
        if (final / "vlm").is_dir():
            shutil.copytree(final / "vlm", folder / "vlm", dirs_exist_ok=True)

    run_steps(run, model, opt, gen, cfg, loss_of, progress, keep=keep)
    policy.save_pretrained(final)
    return final
