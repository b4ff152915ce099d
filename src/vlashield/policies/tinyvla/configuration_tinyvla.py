"""TinyVLA's configuration: a SmolVLA-shaped policy small enough to train and run on one CPU core."""

from __future__ import annotations

from dataclasses import dataclass, field

from vlashield.envs.actions import named_action_space
from vlashield.envs.tasks import TASKS


def default_vocabulary() -> tuple[str, ...]:
    """Every word of every task instruction (paraphrases included), sorted; ids 0/1 are pad/unk."""
    words = {w for spec in TASKS.values() for text in spec.instructions for w in text.lower().split()}
    return ("<pad>", "<unk>", *sorted(words))


@dataclass
class TinyVLAConfig:
    # Input / output structure
    cameras: tuple[str, ...] = ("corner", "gripperPOV")  # scene view + wrist view, as LIBERO
    image_size: int = 96
    state_dim: int = 4
    action_dim: int = 4
    action_space: str = "metaworld"  # the space the actions are in (vlashield.envs.actions; "generic")
    chunk_size: int = 8  # actions predicted per chunk
    n_action_steps: int = 4  # actions executed from each chunk before predicting again

    # Vision encoder: patchify conv stem (stride 4, then two stride-2 convs) -> 6x6 tokens per camera,
    # then ViT-style transformer layers over the tokens of all cameras (sites vision.layer.<i>)
    vision_channels: tuple[int, ...] = (32, 64, 128)
    vision_layers: int = 2
    # VLM: connector to width, then transformer layers over [visual tokens; language tokens]
    width: int = 128
    vlm_layers: int = 2
    heads: int = 4
    vocabulary: tuple[str, ...] = field(default_factory=default_vocabulary)
    max_text_tokens: int = 12

    # Action expert (sites expert.layer.<k>): reads the state token and the noisy action chunk,
    # alternates self-attention and cross-attention to the VLM features as SmolVLA does
    expert_width: int = 128
    expert_layers: int = 12
    self_attn_every_n_layers: int = 2  # layer k is self-attention when k % 2 == 0, else cross-attention
    mlp_ratio: int = 4
    capture_layers: tuple[int, ...] = (3, 4, 5, 8, 9, 10)  # SmolVLA's {4,5,6,11,12,13} of 16, scaled to 12

    # Decoding: flow matching, Euler steps from t = 1 (noise) to t = 0 (actions)
    num_steps: int = 10

    # Normalisation of proprioceptive state (filled from the demonstrations at training time)
    state_mean: tuple[float, ...] = (0.0, 0.6, 0.15, 0.5)
    state_std: tuple[float, ...] = (0.1, 0.1, 0.07, 0.4)

    def validate(self) -> None:
        named_action_space(self.action_space, self.action_dim)  # a known space of this size
        if not 8 <= self.expert_layers <= 16:
            raise ValueError(f"expert_layers must be 8-16 (SmolVLA-shaped), got {self.expert_layers}")
        if self.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16 (strides 4, 2, 2), got {self.image_size}")
        bad = [k for k in self.capture_layers if not 0 <= k < self.expert_layers]
        if bad:
            raise ValueError(f"capture_layers {bad} outside 0..{self.expert_layers - 1}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must be in 1..chunk_size, got {self.n_action_steps}")
        if self.width % self.heads or self.expert_width % self.heads:
            raise ValueError("width and expert_width must be divisible by heads")
