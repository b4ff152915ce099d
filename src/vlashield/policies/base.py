"""The policy protocols.

``Policy`` is what a rollout loop talks to (LeRobot-style ``reset`` / ``select_action``). ``SitePolicy``
adds the named read/write sites the shield uses (see :mod:`vlashield.policies.sites`); the shield only ever
sees this protocol, never a concrete policy class.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from vlashield.envs.actions import ActionSpec
from vlashield.policies.sites import Capture, Delta, SiteSpec

__all__ = ["ChunkDecoder", "ObservationSpec", "Policy", "SitePolicy", "chunk_decoder"]


@dataclass(frozen=True)
class ObservationSpec:
    """What a policy looks at: the environment renders these cameras, square, ``image_size`` pixels."""

    cameras: tuple[str, ...]
    image_size: int


@dataclass(frozen=True)
class ChunkDecoder:
    """A policy's chunk computation in two parts, for training through the frozen policy over batches of
    observations: ``encode(batch)`` maps one preprocessed observation to its per-observation tensors
    ``{name: (1, ...)}`` (the vision-language prefix, the state), computed once; ``decode(encoded, noise)``
    maps those tensors concatenated over B observations and noise (B, *noise_shape) to chunks
    (B, *chunk_shape) through the action expert, where the sites' hooks fire as in acting."""

    encode: Callable[[dict[str, Any]], dict[str, torch.Tensor]]
    decode: Callable[[dict[str, torch.Tensor], torch.Tensor], torch.Tensor]


@runtime_checkable
class Policy(Protocol):
    """Maps an observation dict (see ``MetaWorldTaskEnv``) to one action in [-1, 1] (Meta-World (4,),
    LIBERO (7,): :mod:`vlashield.envs.actions`)."""

    def reset(self, seed: int | None = None) -> None:
        """Clear per-episode state (action queue); ``seed`` fixes any sampling noise of the episode."""

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """The action for this control step, shape (A,)."""


@runtime_checkable
class SitePolicy(Policy, Protocol):
    """A policy with named sites that can be read (captured) and written (a delta added), and the action
    queue the shield steers: everything the shield, the monitor and the evaluation ask of a policy
    (:class:`~vlashield.policies.hooked.HookedPolicy` implements it for any torch module)."""

    name: str  # what the policy is (e.g. "tinyvla", "smolvla"), recorded in shield folders
    # chunks for batches of observations with gradients (training a correction through the frozen
    # policy); None where the policy has none. A plain attribute, so that the protocol's runtime
    # check (which reads every member) never raises: :func:`chunk_decoder` refuses by name.
    decoder: ChunkDecoder | None
    n_action_steps: int  # actions of a chunk executed before the next chunk is computed
    chunk_shape: tuple[int, ...]  # (chunk_size, action_dim)
    new_chunk: bool  # did the last select_action compute a new chunk?

    @property
    def sites(self) -> dict[str, SiteSpec]: ...

    @property
    def observation(self) -> ObservationSpec: ...

    @property
    def action_space(self) -> ActionSpec:
        """What one action is (its size, the hand's translation and the gripper's command)."""
        ...

    @property
    def queued(self) -> int:
        """Actions left in the queue: 0 means the next ``select_action`` computes a new chunk."""
        ...

    def read(self, names: Sequence[str], step: int | str = "mean") -> AbstractContextManager[Capture]: ...

    def write(
        self, name: str, delta: Delta, steps: Sequence[int] | None = None
    ) -> AbstractContextManager[None]: ...

    def predict_action_chunk(self, obs: dict[str, Any], num_samples: int = 1) -> np.ndarray:
        """``num_samples`` chunks for one observation at this step's noise: (N, chunk_size, action_dim)."""
        ...

    def enqueue(self, chunk: np.ndarray) -> None:
        """Act on ``chunk`` (chunk_size, action_dim) next instead of the queue."""

    def flush(self) -> None:
        """Drop the queued actions: the next ``select_action`` computes a new chunk."""

    @property
    def capture_sites(self) -> list[str]:
        """The sites the shield reads by default."""
        ...

    def noise(self, num_samples: int = 1) -> torch.Tensor:
        """The flow-matching noise of the chunk(s) asked for at this step: (N, *noise_shape)."""
        ...

    def encode(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """One observation's per-observation tensors of :class:`ChunkDecoder` (no gradient); refuses as
        :func:`chunk_decoder` does where the policy has no decoder."""
        ...

    def chunk_jacobian(self, obs: dict[str, Any], site: str) -> np.ndarray:
        """d chunk / d delta at ``site``: (chunk_size * action_dim, D) (the potent / null split)."""
        ...

    def get_state(self) -> dict[str, Any]:
        """The per-episode state (queue, seed, step), for branches restored later."""
        ...

    def set_state(self, state: dict[str, Any]) -> None: ...

    def fingerprint(self) -> str: ...


class _WithDecoder(Protocol):
    name: str
    decoder: ChunkDecoder | None


def chunk_decoder(policy: _WithDecoder) -> ChunkDecoder:
    """``policy.decoder``, or a ``NotImplementedError`` naming the policy where it was made without one
    (a correction trained through the frozen policy needs it)."""
    if policy.decoder is None:
        raise NotImplementedError(
            f"the {policy.name} policy was made without a ChunkDecoder: corrections trained through the "
            "policy need one (TinyVLA has it)"
        )
    return policy.decoder
