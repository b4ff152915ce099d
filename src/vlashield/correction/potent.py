"""The potent / null split of a site: which changes of its activation change the action chunk at all.

At a state s, J_s = d chunk / d delta ``(chunk_size * action_dim, D)`` for a delta (D,) added to the site
(``HookedPolicy.chunk_jacobian``: every token, every denoising step, the chunk's own noise). The potent
space is spanned by the top eigenvectors of G = mean_s J_s^T J_s (D, D) - the right singular vectors of
the stacked Jacobians - up to the smallest rank r whose eigenvalues hold ``energy`` (0.99) of trace(G);
the rest is the null space, where a correction moves the activation but (to first order) not the action.
``variance_fraction(basis, cov)`` = trace(P cov) / trace(cov), P the projector on the potent space: how
much of the activations' variance (or of the U_k subspace's) lies where it can reach the action.

``JacobianRecorder`` wraps a policy for ``run_episode``: before every ``every``-th new chunk it records
J_s at that state, then acts as the policy would (the recording leaves actions unchanged).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from vlashield.policies.base import SitePolicy

__all__ = ["JacobianRecorder", "potent_basis", "reachable_share", "variance_fraction"]


def potent_basis(jacobians: Sequence[np.ndarray], energy: float = 0.99) -> tuple[np.ndarray, np.ndarray]:
    """(D, r) orthonormal potent basis and G's eigenvalues (D,), largest first."""
    if not jacobians:
        raise ValueError("the potent split needs at least one Jacobian")
    if not 0 < energy <= 1:
        raise ValueError(f"energy must be in (0, 1], got {energy}")
    widths = {j.shape[1] for j in jacobians}
    if len(widths) != 1 or any(j.ndim != 2 or not np.isfinite(j).all() for j in jacobians):
        raise ValueError("Jacobians must be finite (A, D) arrays of one width D")
    gram = sum(j.T @ j for j in jacobians) / len(jacobians)
    eigenvalues, vectors = np.linalg.eigh(gram)
    order = np.argsort(eigenvalues)[::-1]
    eigenvalues, vectors = np.clip(eigenvalues[order], 0.0, None), vectors[:, order]
    total = eigenvalues.sum()
    if total <= 0:
        return vectors[:, :0], eigenvalues
    rank = int(np.searchsorted(np.cumsum(eigenvalues) / total, energy - 1e-12) + 1)
    return vectors[:, :rank], eigenvalues


def variance_fraction(basis: np.ndarray, cov: np.ndarray) -> float:
    """trace(P cov) / trace(cov) for P = basis basis^T (basis (D, r) orthonormal, cov (D, D))."""
    return float(np.trace(basis.T @ cov @ basis) / np.trace(cov))


def reachable_share(
    jacobians: Sequence[np.ndarray], changes: np.ndarray, basis: np.ndarray | None = None
) -> float:
    """How much of wanted action changes a site delta can reach, to first order: the mean over points of
    ||P_i c_i||^2 / ||c_i||^2, P_i the projector on the span of J_i B (J_i (A, D) the point's Jacobian
    restricted to the actions that count, c_i (A,) the wanted change, B (D, k) the delta's basis; None:
    the whole site)."""
    shares = []
    for j, c in zip(jacobians, np.asarray(changes, dtype=np.float64), strict=True):
        u, singular, _ = np.linalg.svd(j if basis is None else j @ basis, full_matrices=False)
        u = u[:, singular > 1e-6 * np.linalg.norm(j, 2)]  # directions J reaches, relative to J's scale
        total = float(c @ c)
        if total > 0:
            shares.append(float(np.sum((u.T @ c) ** 2)) / total)
    if not shares:
        raise ValueError("reachable_share needs at least one non-zero change")
    return float(np.mean(shares))


class JacobianRecorder:
    """A policy that records ``chunk_jacobian(obs, site)`` before every ``every``-th new chunk."""

    def __init__(self, policy: SitePolicy, site: str, every: int = 3):
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.policy, self.site, self.every = policy, site, every
        self.jacobians: list[np.ndarray] = []
        self._chunks = 0

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self._chunks = 0

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        if self.policy.queued == 0:
            if self._chunks % self.every == 0:
                self.jacobians.append(self.policy.chunk_jacobian(obs, self.site))
            self._chunks += 1
        return self.policy.select_action(obs)
