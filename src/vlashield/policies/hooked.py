"""The generic adapter: any PyTorch policy plus a site table becomes a vla-shield policy.

Example: shielding your own model whose action expert is ``model.decoder.blocks[k]``::

    sites = {
        f"expert.layer.{k}": SiteSpec(
            name=f"expert.layer.{k}",
            read=HookPoint(f"decoder.blocks.{k}", "output"),
            write=HookPoint(f"decoder.blocks.{k}", "output"),
            width=512,
            per_denoise_step=True,
        )
        for k in (2, 5)
    }
    policy = HookedPolicy(model, sites, predict_chunk=lambda batch, noise: model.sample(batch, noise),
                          chunk_shape=(50, 7), preprocess=my_obs_to_batch, n_action_steps=4,
                          action_space=LIBERO_ACTIONS)  # the space its actions are in: halts hold the
                                                        # gripper, retries move the hand (envs.actions)
    with policy.read(["expert.layer.5"]) as capture:
        action = policy.select_action(obs)
    capture.latest()["expert.layer.5"]        # (1, 512)

``predict_chunk(batch, noise)`` maps one observation's batch and N noise chunks ``(N, *chunk_shape)`` to N
action chunks ``(N, *chunk_shape)``, computing the observation's prefix once. The noise is explicit: by
default the chunk asked for at control step t of an episode reset with seed s starts from noise drawn
from (s, t, i) for candidate i, so two runs of the same episode draw the same noise at the same step,
whatever they did in between (a shielded and an unshielded run differ only by what the shield did), and
candidate 0 of ``num_samples`` is the chunk the policy would act on.
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
import torch
from torch import nn

from vlashield.envs.actions import ActionSpec
from vlashield.policies.base import ChunkDecoder, chunk_decoder
from vlashield.policies.sites import Capture, Delta, SiteHooks, SiteSpec

__all__ = ["HookedPolicy", "chunk_noise"]


def chunk_noise(seed: int, step: int, num_samples: int, shape: tuple[int, ...]) -> torch.Tensor:
    """The flow-matching noise of the chunks asked for at ``step`` of the episode with ``seed``:
    ``(num_samples, *shape)`` float32, candidate i drawn from its own stream (seed, step, i)."""
    draws = []
    for i in range(num_samples):
        key = int(np.random.SeedSequence([int(seed), int(step), i]).generate_state(1)[0])
        draws.append(torch.randn(shape, generator=torch.Generator().manual_seed(key)))
    return torch.stack(draws)


class HookedPolicy:
    """Action queue (LeRobot's ``select_action``) + named sites over a torch module."""

    def __init__(
        self,
        model: nn.Module,
        sites: dict[str, SiteSpec],
        predict_chunk: Callable[[dict[str, Any], torch.Tensor], torch.Tensor],
        *,
        chunk_shape: tuple[int, int],
        n_action_steps: int,
        preprocess: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        name: str = "custom",
        noise_shape: tuple[int, int] | None = None,
        action_space: ActionSpec | None = None,
        decoder: ChunkDecoder | None = None,
    ):
        if n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1, got {n_action_steps}")
        self.model = model.eval()
        self.name = name
        self.chunk_shape = tuple(chunk_shape)
        self.noise_shape = tuple(noise_shape or chunk_shape)  # wider where the model pads its actions
        # the space the caller declares; none: a generic one, naming no hand or gripper
        self.action_space = action_space or ActionSpec(self.chunk_shape[1])
        if self.action_space.dim != self.chunk_shape[1]:
            raise ValueError(f"a {self.action_space.dim}-d action space for {self.chunk_shape[1]}-d chunks")
        self.n_action_steps = n_action_steps
        self._predict_chunk = predict_chunk
        self._preprocess = preprocess or (lambda obs: obs)
        self.decoder = decoder  # None: no correction can be trained through this policy
        self.hooks = SiteHooks(model, sites)
        self._queue: deque[np.ndarray] = deque()
        self.seed = 0  # the episode's seed: keys the chunk noise with the step
        self.step = 0  # control steps (select_action calls) since reset
        self.new_chunk = False  # did the last select_action compute a new chunk?

    @property
    def sites(self) -> dict[str, SiteSpec]:
        return self.hooks.sites

    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue and the step count; ``seed`` keys the episode's chunk noise."""
        self._queue.clear()
        self.seed = 0 if seed is None else int(seed)
        self.step = 0

    def flush(self) -> None:
        """Drop the queued actions (the noise stream is keyed on the step, so nothing is reseeded): the
        next ``select_action`` computes a new chunk."""
        self._queue.clear()

    def enqueue(self, chunk: np.ndarray) -> None:
        """Act on ``chunk`` (chunk_size, action_dim) instead of the queue: its first n_action_steps."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.shape != self.chunk_shape:
            raise ValueError(f"chunk must be {self.chunk_shape}, got {chunk.shape}")
        self._queue = deque(chunk[: self.n_action_steps])

    def noise(self, num_samples: int = 1) -> torch.Tensor:
        """The noise of the chunk(s) asked for at this step (module doc): (num_samples, *noise_shape)."""
        return chunk_noise(self.seed, self.step, num_samples, self.noise_shape)

    @torch.no_grad()
    def predict_action_chunk(
        self, obs: dict[str, Any], num_samples: int = 1, noise: torch.Tensor | None = None
    ) -> np.ndarray:
        """``num_samples`` action chunks for one observation, one prefix pass: (N, chunk_size, action_dim)
        float64. ``noise`` (N, *noise_shape) overrides this step's noise (module doc)."""
        if noise is None:
            noise = self.noise(num_samples)
        elif tuple(noise.shape) != (num_samples, *self.noise_shape):
            raise ValueError(f"noise must be {(num_samples, *self.noise_shape)}, got {tuple(noise.shape)}")
        batch = self._preprocess(obs)
        self.hooks.start_chunk()
        chunk = self._predict_chunk(batch, noise)
        self.hooks.finish_chunk()
        if tuple(chunk.shape) != (num_samples, *self.chunk_shape):
            raise ValueError(
                f"predict_chunk must return {(num_samples, *self.chunk_shape)}, got {tuple(chunk.shape)}"
            )
        actions = chunk.double().numpy()
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError("policy produced non-finite actions")
        return actions

    def encode(self, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
        """The per-observation tensors of :class:`ChunkDecoder` for one environment observation."""
        with torch.no_grad():
            return chunk_decoder(self).encode(self._preprocess(obs))

    def get_state(self) -> dict[str, Any]:
        """Everything a branch needs to act on as this policy would: the action queue (copies), the
        episode seed and the step."""
        return {"queue": [a.copy() for a in self._queue], "seed": self.seed, "step": self.step}

    def set_state(self, state: dict[str, Any]) -> None:
        """Return to a state from :meth:`get_state` (which is left as it was)."""
        self._queue = deque(a.copy() for a in state["queue"])
        self.seed, self.step = int(state["seed"]), int(state["step"])

    @property
    def queued(self) -> int:
        """Actions left in the queue: 0 means the next ``select_action`` computes a new chunk."""
        return len(self._queue)

    def chunk_jacobian(self, obs: dict[str, Any], site: str) -> np.ndarray:
        """d chunk / d delta: ``(chunk_size * action_dim, D)``, for a delta (D,) added to ``site`` at every
        token and denoising step, at the noise the next chunk will be drawn with (acting afterwards is
        unchanged)."""
        width = self.hooks.spec(site).width
        batch = self._preprocess(obs)
        noise = self.noise()

        def chunk_of(delta: torch.Tensor) -> torch.Tensor:
            with self.hooks.write(site, delta):
                self.hooks.start_chunk()
                return self._predict_chunk(batch, noise).flatten()

        try:
            jacobian = torch.autograd.functional.jacobian(chunk_of, torch.zeros(width), vectorize=True)
        finally:
            self.hooks.discard_chunk()
        return jacobian.double().numpy()

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """The next action; a new chunk is computed only when the queue is empty."""
        self.new_chunk = not self._queue
        if self.new_chunk:
            self.enqueue(self.predict_action_chunk(obs)[0])
        self.step += 1
        return self._queue.popleft()

    def read(self, names: Sequence[str], step: int | str = "mean") -> AbstractContextManager[Capture]:
        return self.hooks.read(names, step)

    def write(
        self, name: str, delta: Delta, steps: Sequence[int] | None = None
    ) -> AbstractContextManager[None]:
        return self.hooks.write(name, delta, steps)

    def fingerprint(self) -> str:
        """sha256 over the weights and the site table: artifacts record it to refuse other policies."""
        digest = hashlib.sha256()
        for key, value in sorted(self.model.state_dict().items()):
            digest.update(key.encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
        digest.update(json.dumps(sorted(self.sites)).encode())
        return digest.hexdigest()[:16]
