"""Observation pre-processing for TinyVLA: images, normalised state and instruction tokens."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from vlashield.policies.tinyvla.configuration_tinyvla import TinyVLAConfig

__all__ = ["TinyVLAProcessor"]


class TinyVLAProcessor:
    """Turns environment observations (or stacked dataset arrays) into model batches."""

    def __init__(self, cfg: TinyVLAConfig):
        self.cfg = cfg
        self._ids = {w: i for i, w in enumerate(cfg.vocabulary)}
        self._mean = torch.tensor(cfg.state_mean, dtype=torch.float32)
        self._std = torch.tensor(cfg.state_std, dtype=torch.float32)

    def tokenize(self, text: str) -> list[int]:
        """Lower-cased words -> ids (1 = unknown), padded with 0 / cut to ``max_text_tokens``."""
        ids = [self._ids.get(w, 1) for w in text.lower().split()][: self.cfg.max_text_tokens]
        return ids + [0] * (self.cfg.max_text_tokens - len(ids))

    def images(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 (B, C, H, W, 3) -> float (B, C, 3, H, W) in [-0.5, 0.5]."""
        if frames.dtype != np.uint8 or frames.shape[-3:] != (self.cfg.image_size, self.cfg.image_size, 3):
            raise ValueError(
                f"expected uint8 images of shape (..., {self.cfg.image_size}, {self.cfg.image_size}, 3), "
                f"got {frames.dtype} {frames.shape}"
            )
        return torch.from_numpy(frames).permute(0, 1, 4, 2, 3).float().div_(255.0).sub_(0.5)

    def state(self, state: np.ndarray) -> torch.Tensor:
        return (torch.as_tensor(state, dtype=torch.float32) - self._mean) / self._std

    def __call__(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """One environment observation -> a batch of one."""
        missing = [c for c in self.cfg.cameras if c not in obs["images"]]
        if missing:
            raise ValueError(f"observation lacks camera(s) {missing}; TinyVLA needs {list(self.cfg.cameras)}")
        frames = np.stack([obs["images"][c] for c in self.cfg.cameras])[None]
        state = np.asarray(obs["state"], dtype=np.float32)
        if state.shape != (self.cfg.state_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be {self.cfg.state_dim} finite numbers, got {state}")
        return {
            "images": self.images(frames),
            "state": self.state(state[None]),
            "tokens": torch.tensor([self.tokenize(obs["instruction"])], dtype=torch.long),
        }
