"""The residual correction at run time: delta = bound(U_k f_theta(c)) for the chunk about to be computed.

c is built exactly as in training (:mod:`vlashield.correction.training`): the risk head's z_t, the task
one-hot, the conditioner's failure-type posterior and the last W steps of the correction site (standardised
with the subspace mean and the training split's spread). The flow's noise is drawn from a key the caller
names (the rescue test and the shield use (seed, episode seed, step)), so a correction is reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vlashield.correction.corrector import Corrector
from vlashield.correction.training import load_flow

__all__ = ["ResidualCorrection"]


class ResidualCorrection:
    """One role's flow (``conceptor``, ``gaussian``, ``own_encoder``) over ``corrector``'s subspace."""

    def __init__(self, corrector: Corrector, folder: str | Path, role: str = "conceptor"):
        self.corrector, self.role, self.folder = corrector, role, Path(folder)  # folder: where it was read
        self.conditioner, self.flow, self.meta = load_flow(Path(folder), role)
        if self.meta.get("site") not in (None, corrector.site):
            raise ValueError(f"the {role} flow is for site {self.meta['site']}, not {corrector.site}")
        self.tasks: list[str] = list(self.meta["tasks"])
        self.failure_types: list[str] = list(self.meta.get("failure_types", []))
        self.site_std = np.asarray(self.meta["site_std"], dtype=np.float32)
        self.config = self.meta["config"]
        self.max_norm = float(self.meta["figures"]["max_norm"])

    @property
    def site(self) -> str:
        return self.corrector.site

    def _task(self, task: str) -> torch.Tensor:
        if task not in self.tasks:
            raise ValueError(f"the {self.role} flow was trained on tasks {self.tasks}, not {task!r}")
        return torch.as_tensor([[float(t == task) for t in self.tasks]])

    @torch.no_grad()
    def type_posterior(self, z: np.ndarray) -> dict[str, float]:
        """P(failure type | z_t) of the conditioner (z (z_dim,)); empty for the own-encoder control."""
        if self.role == "own_encoder" or not self.failure_types:
            return {}
        zs = (
            torch.as_tensor(z, dtype=torch.float32)[None] - self.conditioner.z_mean
        ) / self.conditioner.z_std
        p = torch.softmax(self.conditioner.posterior(zs), dim=1)[0].numpy()
        return dict(zip(self.failure_types, p.tolist()))

    @torch.no_grad()
    def delta(self, z: np.ndarray, site_window: np.ndarray, task: str, key: Sequence[int]) -> torch.Tensor:
        """The residual (D,) float32 from z_t (z_dim,) and the site's last W records (W, D); the flow's
        noise is drawn from the stream named by ``key`` (e.g. (seed, episode seed, step))."""
        window = (np.asarray(site_window, dtype=np.float32) - self.corrector.subspace.mean_) / self.site_std
        cond = self.conditioner(
            torch.as_tensor(z, dtype=torch.float32)[None],
            self._task(task),
            torch.as_tensor(window, dtype=torch.float32)[None],
        )
        generator = torch.Generator().manual_seed(int(np.random.SeedSequence(list(key)).generate_state(1)[0]))
        x = self.flow.sample(cond, generator, self.config["sample_steps"], self.config["method"])
        lifted = self.corrector.residual(x.double().numpy(), self.max_norm, self.config["potent_only"])
        return torch.as_tensor(lifted[0], dtype=torch.float32)
