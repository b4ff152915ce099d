"""Residual targets: where a correction should move a failure-like state, in U_k coordinates.

For a state a (k,) in subspace coordinates (``PCASubspace.project``: the site's activation minus the
training mean, on U_k; units of the site's activations) from an episode of failure type f, the target
correction is

    t(a) = M_f a - a,    M_f = (C_success OR C_recovery) AND NOT C_f,

(C_success or C_recovery alone where the training data holds only one of the two), the displacement
from a to its image under the conceptor that keeps what successful and recovering
states share and removes what states heading to failure of type f occupy. ``lift(t)`` is the change
of the site's activation (D,). A state already inside the success/recovery region and outside C_f has
M_f a ~ a and a target ~ 0.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from vlashield.correction.conceptors import conceptor_and, conceptor_not, conceptor_or

__all__ = ["conceptor_targets", "target_maps"]


def target_maps(conceptors: Mapping[str, np.ndarray], failure_types: list[str]) -> dict[str, np.ndarray]:
    """M_f (k, k) for each failure type f in ``failure_types`` from the conceptors ``success`` and
    ``recovery`` (either alone where the training data had only one of the two classes) and ``type.<f>``."""
    good_classes = [conceptors[n] for n in ("success", "recovery") if n in conceptors]
    missing = [f"type.{f}" for f in failure_types if f"type.{f}" not in conceptors]
    if missing or not good_classes:
        raise KeyError(f"residual targets need the conceptors {missing or ['success or recovery']}")
    good = good_classes[0] if len(good_classes) == 1 else conceptor_or(*good_classes)
    return {f: conceptor_and(good, conceptor_not(conceptors[f"type.{f}"])) for f in failure_types}


def conceptor_targets(a: np.ndarray, failure_type: np.ndarray, maps: Mapping[str, np.ndarray]) -> np.ndarray:
    """Targets (N, k) for states ``a`` (N, k) of episodes of ``failure_type`` (N,) names: M_f a - a."""
    a = np.asarray(a, dtype=np.float64)
    failure_type = np.asarray(failure_type)
    if a.ndim != 2 or failure_type.shape != (len(a),):
        raise ValueError(f"states (N, k) need (N,) failure types, got {a.shape}, {failure_type.shape}")
    unknown = sorted(set(failure_type) - set(maps))
    if unknown:
        raise KeyError(f"no target map for failure types {unknown}; have {sorted(maps)}")
    out = np.zeros_like(a)
    for f, m in maps.items():
        rows = failure_type == f
        out[rows] = a[rows] @ m - a[rows]  # M symmetric: (M a)^T = a^T M
    return out
