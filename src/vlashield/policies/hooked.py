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
    policy = HookedPolicy(model, sites, predict_chunk=lambda batch, gen: model.sample(batch, gen),
                          preprocess=my_obs_to_batch, n_action_steps=4)
    with policy.read(["expert.layer.5"]) as capture:
        action = policy.select_action(obs)
    capture.latest()["expert.layer.5"]        # (1, 512)

``predict_chunk(batch, generator)`` returns ``(B, chunk_size, action_dim)``; ``generator`` is seeded by
``reset(seed)`` so that flow-matching noise, and hence actions, are fixed by the episode seed.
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

from vlashield.policies.sites import Capture, Delta, SiteHooks, SiteSpec

__all__ = ["HookedPolicy"]


class HookedPolicy:
    """Action queue (LeRobot's ``select_action``) + named sites over a torch module."""

    def __init__(
        self,
        model: nn.Module,
        sites: dict[str, SiteSpec],
        predict_chunk: Callable[[dict[str, Any], torch.Generator], torch.Tensor],
        *,
        n_action_steps: int,
        preprocess: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        name: str = "custom",
    ):
        if n_action_steps < 1:
            raise ValueError(f"n_action_steps must be >= 1, got {n_action_steps}")
        self.model = model.eval()
        self.name = name
        self.n_action_steps = n_action_steps
        self._predict_chunk = predict_chunk
        self._preprocess = preprocess or (lambda obs: obs)
        self.hooks = SiteHooks(model, sites)
        self._queue: deque[np.ndarray] = deque()
        self._generator = torch.Generator().manual_seed(0)
        self.new_chunk = False  # did the last select_action compute a new chunk?

    @property
    def sites(self) -> dict[str, SiteSpec]:
        return self.hooks.sites

    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue; ``seed`` fixes the flow-matching noise of the episode."""
        self._queue.clear()
        self._generator.manual_seed(0 if seed is None else int(seed))

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, Any]) -> np.ndarray:
        """One chunk of actions for one observation: ``(chunk_size, action_dim)`` float64."""
        batch = self._preprocess(obs)
        self.hooks.start_chunk()
        chunk = self._predict_chunk(batch, self._generator)
        self.hooks.finish_chunk()
        if chunk.dim() != 3 or chunk.shape[0] != 1:
            raise ValueError(
                f"predict_chunk must return (1, chunk_size, action_dim), got {tuple(chunk.shape)}"
            )
        actions = chunk[0].double().numpy()
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError("policy produced non-finite actions")
        return actions

    def get_state(self) -> dict[str, Any]:
        """Everything a branch needs to act on as this policy would: the action queue and the noise
        generator's state (copies)."""
        return {"queue": [a.copy() for a in self._queue], "generator": self._generator.get_state()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Return to a state from :meth:`get_state` (which is left as it was)."""
        self._queue = deque(a.copy() for a in state["queue"])
        self._generator.set_state(state["generator"])

    @property
    def queued(self) -> int:
        """Actions left in the queue: 0 means the next ``select_action`` computes a new chunk."""
        return len(self._queue)

    def chunk_jacobian(self, obs: dict[str, Any], site: str) -> np.ndarray:
        """d chunk / d delta: ``(chunk_size * action_dim, D)``, for a delta (D,) added to ``site`` at every
        token and denoising step, at the noise the next chunk will be drawn with (the generator is left
        where it was, so acting afterwards is unchanged)."""
        width = self.hooks.spec(site).width
        batch = self._preprocess(obs)
        state = self._generator.get_state()

        def chunk_of(delta: torch.Tensor) -> torch.Tensor:
            with self.hooks.write(site, delta):
                self.hooks.start_chunk()
                return self._predict_chunk(batch, torch.Generator().set_state(state)).flatten()

        try:
            jacobian = torch.autograd.functional.jacobian(chunk_of, torch.zeros(width), vectorize=True)
        finally:
            self.hooks.discard_chunk()
        return jacobian.double().numpy()

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """The next action; a new chunk is computed only when the queue is empty."""
        self.new_chunk = not self._queue
        if self.new_chunk:
            self._queue.extend(self.predict_action_chunk(obs)[: self.n_action_steps])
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
