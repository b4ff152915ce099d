"""The ``Corrector`` artifact: what the correction stage fitted at one site of one policy, in one folder.

``DIR/corrector.safetensors`` holds the subspace (``subspace.mean`` (D,), ``subspace.basis`` (D, k)) and
the conceptors in U_k coordinates (``conceptor.<name>`` (k, k); names ``success``, ``recovery``,
``failure`` and ``type.<failure type>``) and, once ``vla-shield potent`` has run, the potent basis of the
site (``potent.basis`` (D, r)); ``DIR/corrector.json`` the :class:`CorrectionConfig`, the site,
its width D, the policy fingerprint, the aperture and the explained variance. ``from_pretrained`` refuses
a corrector made for another policy, or for a site the policy does not have or has at another width,
naming which.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.correction.configuration_correction import CorrectionConfig
from vlashield.correction.subspace import PCASubspace
from vlashield.policies.base import SitePolicy

__all__ = ["Corrector", "bounded", "open_corrector"]

STEM = "corrector"


def bounded(delta: np.ndarray, max_norm: float) -> np.ndarray:
    """Rows of ``delta`` (N, D) scaled down to norm <= max_norm."""
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    return delta * np.minimum(1.0, max_norm / np.maximum(norm, 1e-12))


class Corrector:
    def __init__(
        self,
        config: CorrectionConfig,
        site: str,
        policy_fingerprint: str,
        subspace: PCASubspace,
        aperture: float,
        conceptors: Mapping[str, np.ndarray],
    ):
        k = subspace.n_components
        for name, c in conceptors.items():
            if c.shape != (k, k):
                raise ValueError(f"conceptor {name!r} is {c.shape}, the subspace has {k} components")
        self.config, self.site, self.policy_fingerprint = config, site, policy_fingerprint
        self.subspace, self.aperture, self.conceptors = subspace, float(aperture), dict(conceptors)
        self.potent_basis: np.ndarray | None = None  # (D, r): potent.py

    @property
    def width(self) -> int:
        return self.subspace.width

    def residual(self, x: np.ndarray, max_norm: float, potent_only: bool = False) -> np.ndarray:
        """Corrections x (N, k) in U_k coordinates -> changes of the site's activation (N, D): U_k x, with
        ``potent_only`` projected on the potent space, then cut to norm <= ``max_norm``."""
        lifted = self.subspace.lift(x)
        if potent_only:
            if self.potent_basis is None:
                raise ValueError(
                    "potent_only needs the corrector's potent basis: run `vla-shield potent` first"
                )
            lifted = lifted @ self.potent_basis @ self.potent_basis.T
        return bounded(lifted, max_norm)

    def save_pretrained(self, path: str | Path) -> None:
        tensors = {
            "subspace.mean": torch.from_numpy(self.subspace.mean_),
            "subspace.basis": torch.from_numpy(self.subspace.basis_),
            **{f"conceptor.{name}": torch.from_numpy(c) for name, c in self.conceptors.items()},
        }
        if self.potent_basis is not None:
            tensors["potent.basis"] = torch.from_numpy(self.potent_basis)
        meta = {
            "config": config_to_dict(self.config),
            "site": self.site,
            "width": self.width,
            "policy_fingerprint": self.policy_fingerprint,
            "aperture": self.aperture,
            "explained_variance_ratio": self.subspace.explained_variance_ratio_.tolist(),
        }
        save_artifact(path, STEM, tensors, meta)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        policy_fingerprint: str | None = None,
        sites: Mapping[str, int] | None = None,
    ) -> Corrector:
        """Load ``path``; with ``policy_fingerprint`` / ``sites`` (site -> width of the policy it is
        meant for), refuse a corrector made for another policy or site width."""
        path = Path(path)
        tensors, meta = load_artifact(path, STEM, "corrector")
        try:
            config = config_from_dict(CorrectionConfig, meta["config"])
            site, width, fingerprint = meta["site"], int(meta["width"]), meta["policy_fingerprint"]
            subspace = PCASubspace(config.n_components)
            subspace.mean_ = tensors["subspace.mean"].double().numpy()
            subspace.basis_ = tensors["subspace.basis"].double().numpy()
            subspace.explained_variance_ratio_ = np.asarray(meta["explained_variance_ratio"])
            aperture = float(meta["aperture"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path / 'corrector.json'} does not describe a corrector ({err})") from err
        if subspace.basis_.shape != (width, config.n_components) or subspace.mean_.shape != (width,):
            raise ValueError(f"{path}: subspace tensors do not match width {width} x {config.n_components}")
        if policy_fingerprint is not None and fingerprint != policy_fingerprint:
            raise ValueError(
                f"{path} is a corrector for policy {fingerprint}, not for this policy ({policy_fingerprint})"
            )
        if sites is not None:
            if site not in sites:
                raise ValueError(f"{path} corrects site {site!r}, which this policy does not have")
            if sites[site] != width:
                raise ValueError(
                    f"{path} corrects {site} at width {width}; this policy's {site} is {sites[site]} wide"
                )
        conceptors = {
            name.removeprefix("conceptor."): t.double().numpy()
            for name, t in tensors.items()
            if name.startswith("conceptor.")
        }
        corrector = cls(config, site, fingerprint, subspace, aperture, conceptors)
        if "potent.basis" in tensors:
            corrector.potent_basis = tensors["potent.basis"].double().numpy()
            if corrector.potent_basis.shape[0] != width:
                shape = corrector.potent_basis.shape
                raise ValueError(f"{path}: potent basis {shape} for a site {width} wide")
        return corrector


def open_corrector(dataset: Any, run: str | Path, policy: SitePolicy | None = None) -> Corrector:
    """``RUN/corrector/`` for the policy and sites ``dataset`` was collected with; with ``policy`` (the
    one a stage will run), refuse it unless it is that policy."""
    fingerprint = dataset.manifest["policy_fingerprint"]
    if policy is not None and policy.fingerprint() != fingerprint:
        raise ValueError(f"{dataset.path} was collected with another policy than the one given")
    return Corrector.from_pretrained(Path(run) / "corrector", fingerprint, dataset.sites)
