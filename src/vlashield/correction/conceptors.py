"""Conceptors and their Boolean algebra (Jaeger 2014, "Controlling recurrent neural network dynamics by
conceptors", §3.8-3.9), on states given as rows of X (N, d).

A conceptor is the soft projector C = R (R + aperture^-2 I)^-1 of the states' correlation matrix
R = X^T X / N: with R = V diag(s) V^T, C = V diag(s / (s + aperture^-2)) V^T, eigenvalues in [0, 1). Its
*quota* trace(C) / d is the fraction of the d dimensions the states occupy. The operations, for
symmetric C, B with eigenvalues in [0, 1]:

- NOT C = I - C
- C AND B = W (W^T (C^+ + B^+ - I) W)^-1 W^T, with W an orthonormal basis of range(C) ∩ range(B) and
  ^+ the pseudo-inverse (= (C^-1 + B^-1 - I)^-1 where both are invertible);
- C OR B = NOT (NOT C AND NOT B) (De Morgan; = C(R + Q) for C = C(R), B = C(Q) at one aperture).

The pseudo-inverse form keeps projectors (eigenvalues exactly 0 or 1) exact: P AND P = P, C AND NOT C
= 0 for a projector, the OR of orthogonal projectors projects on the sum of their ranges.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["Conceptor", "choose_aperture", "conceptor_and", "conceptor_not", "conceptor_or", "quota"]

RANK_TOL = 1e-9  # eigenvalues below this (relative to 1) count as zero when taking ranges


def _check_states(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"states must be a non-empty (N, d) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("states hold NaN or inf")
    return x


def _eigh(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s, v = np.linalg.eigh((c + c.T) / 2)
    return s, v


def _range_basis(c: np.ndarray) -> np.ndarray:
    """(d, r) orthonormal basis of range(C)."""
    s, v = _eigh(c)
    return v[:, s > RANK_TOL]


def _pinv_sym(c: np.ndarray) -> np.ndarray:
    s, v = _eigh(c)
    inv = np.where(s > RANK_TOL, 1.0 / np.where(s > RANK_TOL, s, 1.0), 0.0)
    return (v * inv) @ v.T


def conceptor_not(c: np.ndarray) -> np.ndarray:
    """NOT C = I - C."""
    return np.eye(len(c)) - c


def conceptor_and(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C AND B = W (W^T (C^+ + B^+ - I) W)^-1 W^T over W = basis of range(C) ∩ range(B)."""
    if c.shape != b.shape or c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"conceptors must be square and of one size, got {c.shape} and {b.shape}")
    d = len(c)
    p_c, p_b = _range_basis(c), _range_basis(b)
    # range(C) ∩ range(B) = null space of (I - P_C) + (I - P_B), both PSD
    outside = 2 * np.eye(d) - p_c @ p_c.T - p_b @ p_b.T
    s, v = _eigh(outside)
    w = v[:, s < RANK_TOL]
    if w.shape[1] == 0:
        return np.zeros_like(c)
    inner = w.T @ (_pinv_sym(c) + _pinv_sym(b) - np.eye(d)) @ w
    out = w @ np.linalg.inv(inner) @ w.T
    return (out + out.T) / 2


def conceptor_or(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C OR B = NOT (NOT C AND NOT B)."""
    return conceptor_not(conceptor_and(conceptor_not(c), conceptor_not(b)))


def quota(c: np.ndarray) -> float:
    """trace(C) / d: the fraction of the space the conceptor's states occupy, in [0, 1]."""
    return float(np.trace(c) / len(c))


def _correlation(x: np.ndarray) -> np.ndarray:
    return x.T @ x / len(x)


def choose_aperture(x: np.ndarray, grid: np.ndarray | None = None) -> float:
    """Jaeger's rule (2014, §3.8.4): the aperture on ``grid`` (default 10^-2 .. 10^3) where
    ||C(aperture)||_F^2 grows fastest in log(aperture), for the states X (N, d)."""
    x = _check_states(x)
    grid = np.logspace(-2, 3, 101) if grid is None else np.asarray(grid, dtype=np.float64)
    s = np.clip(np.linalg.eigvalsh(_correlation(x)), 0.0, None)
    norm2 = np.array([np.sum((s / (s + a**-2)) ** 2) for a in grid])
    growth = np.gradient(norm2, np.log(grid))
    return float(grid[int(np.argmax(growth))])


class Conceptor:
    """``Conceptor(aperture).fit(X)``: ``C_`` (d, d), ``eigenvalues_`` (d,), ``quota_``; ``apply(X)`` =
    X C (each row mapped by C)."""

    def __init__(self, aperture: float = 10.0):
        if not aperture > 0:
            raise ValueError(f"aperture must be > 0, got {aperture}")
        self.aperture = float(aperture)
        self.C_: Any = None  # fitted (None until fit): (D, D)

    def fit(self, x: np.ndarray) -> Conceptor:
        x = _check_states(x)
        s, v = _eigh(_correlation(x))
        s = np.clip(s, 0.0, None)
        # C = R (R + aperture^-2 I)^-1, in R's eigenbasis
        self.C_ = (v * (s / (s + self.aperture**-2))) @ v.T
        return self

    def _fitted(self) -> np.ndarray:
        if self.C_ is None:
            raise RuntimeError("Conceptor is not fitted: call fit(X) first")
        return self.C_

    @property
    def eigenvalues_(self) -> np.ndarray:
        """(d,) eigenvalues of C, largest first."""
        return np.sort(np.linalg.eigvalsh(self._fitted()))[::-1]

    @property
    def quota_(self) -> float:
        return quota(self._fitted())

    def apply(self, x: np.ndarray) -> np.ndarray:
        """States (N, d) -> C x for each row (C is symmetric: X C)."""
        x = _check_states(x)
        c = self._fitted()
        if x.shape[1] != len(c):
            raise ValueError(f"states have width {x.shape[1]}, the conceptor {len(c)}")
        return x @ c
