"""The PCA subspace U_k of a site's activations, where corrections live (the paper's §3.6).

``PCASubspace(k).fit(H)`` on activations H (N, D) of the training episodes: ``mean_`` (D,), ``basis_``
(D, k) with orthonormal columns (U_k, the top-k principal directions), ``explained_variance_ratio_``
(k,). ``project(H) = (H - mean) U_k`` (N, k) gives subspace coordinates; ``lift(a) = a U_k^T`` (N, D)
turns a correction in those coordinates into a change of the site's activation (no mean: a
correction is a displacement); ``reconstruct(H)`` = mean + lift(project(H)). Fitted with scikit-learn's
PCA (full SVD, deterministic).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.decomposition import PCA

__all__ = ["PCASubspace"]


class PCASubspace:
    def __init__(self, n_components: int = 48):
        if n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {n_components}")
        self.n_components = n_components
        # fitted (None until fit): mean (D,), basis (D, k), explained variance ratio (k,)
        self.mean_: Any = None
        self.basis_: Any = None
        self.explained_variance_ratio_: Any = None

    @staticmethod
    def _check(h: np.ndarray, width: int | None = None, name: str = "activations") -> np.ndarray:
        h = np.asarray(h, dtype=np.float64)
        if h.ndim != 2 or (width is not None and h.shape[1] != width):
            want = "(N, D)" if width is None else f"(N, {width})"
            raise ValueError(f"{name} must be {want}, got shape {h.shape}")
        if not np.isfinite(h).all():
            raise ValueError(f"{name} hold NaN or inf")
        return h

    def fit(self, h: np.ndarray, within: np.ndarray | None = None) -> PCASubspace:
        """Fit on activations h (N, D); ``within`` (D, r) orthonormal: the principal directions of h's
        part in that span (the potent-restricted subspace; explained variance then of that part)."""
        h = self._check(h)
        if within is not None and (within.ndim != 2 or within.shape[0] != h.shape[1]):
            raise ValueError(f"within must be ({h.shape[1]}, r), got {np.shape(within)}")
        x = h if within is None else h @ within
        if self.n_components > min(x.shape):
            raise ValueError(f"{self.n_components} components need as many steps and dims, got {x.shape}")
        pca = PCA(self.n_components, svd_solver="full").fit(x)
        self.mean_ = h.mean(axis=0)
        self.basis_ = pca.components_.T if within is None else within @ pca.components_.T
        self.explained_variance_ratio_ = pca.explained_variance_ratio_
        return self

    def _fitted(self) -> tuple[np.ndarray, np.ndarray]:
        if self.basis_ is None or self.mean_ is None:
            raise RuntimeError("PCASubspace is not fitted: call fit(H) first")
        return self.mean_, self.basis_

    @property
    def width(self) -> int:
        return len(self._fitted()[0])

    def project(self, h: np.ndarray) -> np.ndarray:
        """Activations (N, D) -> subspace coordinates (N, k)."""
        mean, basis = self._fitted()
        return (self._check(h, len(mean)) - mean) @ basis

    def lift(self, a: np.ndarray) -> np.ndarray:
        """Subspace displacements (N, k) -> activation displacements (N, D)."""
        _, basis = self._fitted()
        return self._check(a, basis.shape[1], "subspace coordinates") @ basis.T

    def reconstruct(self, h: np.ndarray) -> np.ndarray:
        return self._fitted()[0] + self.lift(self.project(h))
