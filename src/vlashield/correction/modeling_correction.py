"""The flow-matching residual f_theta(z_t, c): a conditional flow over k-dim corrections in U_k coordinates.

Conditional flow matching on straight paths (rectified flow; Lipman et al. 2023, Liu et al. 2023): for a
target correction x_1 (k,) and a start x_0 = noise_scale * eps, eps ~ N(0, I), the path is
x_tau = (1 - tau) x_0 + tau x_1 and the velocity to learn is x_1 - x_0:

    loss = E_{tau ~ U(0,1), eps} || v_theta(x_tau, tau, cond) - (x_1 - x_0) ||^2 / k

``sample`` integrates dx / dtau = v_theta from tau = 0 to 1 in ``steps`` Euler or midpoint steps,
starting from ``noise_scale * eps`` with eps drawn from the given generator (deterministic given its
seed; ``noise_scale`` 0 starts every sample at 0 and returns one correction per condition). ``cond``
(B, cond_dim) is what the correction is conditioned on: z_t, the task one-hot and the failure-type
posterior (``training.py`` builds it). The velocity net is an MLP over [x_tau, cond, Fourier(tau)].
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["ResidualFlow"]


class ResidualFlow(nn.Module):
    frequencies: torch.Tensor  # a buffer

    def __init__(self, dim: int, cond_dim: int, hidden: int = 256, layers: int = 3, noise_scale: float = 1.0):
        super().__init__()
        if dim < 1 or cond_dim < 0 or hidden < 1 or layers < 1:
            raise ValueError(f"bad ResidualFlow sizes: dim {dim}, cond_dim {cond_dim}, hidden {hidden}")
        self.dim, self.cond_dim, self.noise_scale = dim, cond_dim, float(noise_scale)
        self.register_buffer("frequencies", torch.arange(1, 9, dtype=torch.float32) * math.pi)
        blocks: list[nn.Module] = [nn.Linear(dim + cond_dim + 16, hidden), nn.SiLU()]
        for _ in range(layers - 1):
            blocks += [nn.Linear(hidden, hidden), nn.SiLU()]
        blocks.append(nn.Linear(hidden, dim))
        self.net = nn.Sequential(*blocks)

    def _check(self, cond: torch.Tensor, x: torch.Tensor | None = None) -> None:
        if cond.ndim != 2 or cond.shape[1] != self.cond_dim:
            raise ValueError(f"cond must be (B, {self.cond_dim}), got {tuple(cond.shape)}")
        if not torch.isfinite(cond).all():
            raise ValueError("cond holds NaN or inf")
        if x is not None and tuple(x.shape) != (len(cond), self.dim):
            raise ValueError(
                f"corrections must be (B, {self.dim}) = ({len(cond)}, {self.dim}), got {tuple(x.shape)}"
            )

    def velocity(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """v_theta(x_tau, tau, cond): x (B, k), tau (B,) in [0, 1], cond (B, cond_dim) -> (B, k)."""
        angles = tau[:, None] * self.frequencies
        return self.net(torch.cat([x, cond, torch.sin(angles), torch.cos(angles)], dim=1))

    def loss(
        self, x1: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The CFM loss of targets x1 (B, k) under cond (B, cond_dim), one tau and eps per row."""
        self._check(cond, x1)
        tau = torch.rand(len(x1), generator=generator)
        x0 = self.noise_scale * torch.randn(x1.shape, generator=generator)
        x_tau = (1 - tau[:, None]) * x0 + tau[:, None] * x1
        return ((self.velocity(x_tau, tau, cond) - (x1 - x0)) ** 2).mean()

    @torch.no_grad()
    def sample(
        self, cond: torch.Tensor, generator: torch.Generator, steps: int = 10, method: str = "euler"
    ) -> torch.Tensor:
        """Corrections (B, k) for cond (B, cond_dim): ``steps`` Euler or midpoint steps from tau 0 to 1."""
        self._check(cond)
        if method not in ("euler", "midpoint") or steps < 1:
            raise ValueError(f"method must be 'euler' or 'midpoint' with steps >= 1, got {method!r}, {steps}")
        x = self.noise_scale * torch.randn((len(cond), self.dim), generator=generator)
        h = 1.0 / steps
        for i in range(steps):
            tau = torch.full((len(cond),), i * h)
            v = self.velocity(x, tau, cond)
            if method == "midpoint":
                v = self.velocity(x + 0.5 * h * v, tau + 0.5 * h, cond)
            x = x + h * v
        return x
