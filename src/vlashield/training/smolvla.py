"""Behaviour cloning of a SmolVLA on vla-shield's scripted demonstrations, with LeRobot's own loss.

For the embedded benchmark: ``vla-shield demos record`` stores (at the checkpoint's cameras and image
size) become SmolVLA batches through the adapter's own preprocessor, and ``SmolVLAPolicy.forward`` (the
flow-matching loss over action chunks) trains every parameter with AdamW. It makes the tiny offline
SmolVLAs the LeRobot and LIBERO tests need (successes and failures from one policy; what they reach:
docs/lerobot-training.md). A SmolVLA checkpoint for real work is fine-tuned with LeRobot's trainer on a
LeRobot dataset instead.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from vlashield.training.demos import load_demos

__all__ = ["finetune_smolvla"]


def finetune_smolvla(
    policy,
    demos: tuple[str, ...],
    steps: int,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    progress: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Train ``policy`` (a :class:`SmolVLAAdapter`) in place on the demonstration stores ``demos`` for
    ``steps`` AdamW steps; returns the loss per step. The policy is left frozen and in eval mode."""
    model = policy.model
    chunk_size, action_dim = policy.chunk_shape
    cameras = policy.observation.cameras
    data = load_demos(demos, cameras, chunk_size)
    if data.chunks.shape[-1] != action_dim or data.states.shape[-1] != policy.state_dim:
        raise ValueError(
            f"the demonstrations have {data.states.shape[-1]}-d states and {data.chunks.shape[-1]}-d "
            f"actions; the policy takes {policy.state_dim} and {action_dim}"
        )
    size = policy.image_size
    if data.images.shape[2:4] != (size, size):
        raise ValueError(f"the demonstrations' images are {data.images.shape[2:4]}, the policy's {size}")
    generator = torch.Generator().manual_seed(seed)
    model.train()
    model.requires_grad_(True)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    losses = []
    try:
        for step in range(steps):
            idx = torch.randint(0, len(data.states), (batch_size,), generator=generator).numpy()
            images = {key: data.images[idx, i] for i, key in enumerate(policy.camera_of)}  # cameras' order
            batch = policy.preprocess_frames(images, data.states[idx], [data.instructions[i] for i in idx])
            batch["action"] = torch.from_numpy(np.ascontiguousarray(data.chunks[idx]))
            batch["action_is_pad"] = torch.zeros(batch_size, chunk_size, dtype=torch.bool)
            loss, _ = model.forward(batch)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
            if progress is not None:
                progress(step + 1, losses[-1])
    finally:
        model.eval()
        model.requires_grad_(False)
    return losses
