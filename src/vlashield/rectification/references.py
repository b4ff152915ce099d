"""A rectifier's references: per task and camera the nominal view every correction is measured against.

A reference is the per-pixel median of nominal first images over fitting seeds (``fit_view``), with its
mask: the pixels whose spread across those layouts stays under ``mask_std`` grey levels (what moves with
the layout, e.g. the object, is left out). The mismatch of an image is its masked mean squared error to
the reference; a correction's *gain* is the share of the mismatch it removes, the fit-quality test's
measure. Saved in the rectifier's folder as ``view.safetensors``: ``<task>/<camera>/reference`` (H, W, 3)
uint8 and ``.../mask`` (H, W) uint8, for every watched camera; the fields of view in ``view.json``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from vlashield.rectification.photometric import noise_level

__all__ = ["References"]


class References:
    """``images`` / ``masks``: task -> camera -> (S, S, 3) uint8 / (S, S) bool for each of ``cameras``;
    ``fovy``: camera -> vertical field of view (degrees) of the cameras turned back."""

    def __init__(
        self,
        images: Mapping[str, Mapping[str, np.ndarray]],
        masks: Mapping[str, Mapping[str, np.ndarray]],
        fovy: Mapping[str, float],
        cameras: tuple[str, ...],
    ):
        self.images = {
            t: {c: np.asarray(refs[c], dtype=np.uint8) for c in cameras} for t, refs in images.items()
        }
        self.masks = {t: {c: np.asarray(masks[t][c], dtype=bool) for c in cameras} for t in images}
        self.fovy = {c: float(v) for c, v in fovy.items()}
        self._noise: dict[tuple[str, str], float] = {}  # (task, camera) -> the reference's noise level

    @property
    def tasks(self) -> list[str]:
        return list(self.images)

    def get(self, task: str, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(reference image, mask) of ``camera`` in ``task``."""
        if task not in self.images:
            raise ValueError(f"the view rectifier has references for tasks {self.tasks}, not {task!r}")
        return self.images[task][camera], self.masks[task][camera]

    def mismatch(self, task: str, camera: str, image: np.ndarray) -> float:
        """The masked mean squared error of ``image`` to the reference (grey levels^2, summed over
        channels): what the fit-quality test compares."""
        ref, mask = self.get(task, camera)
        return float(((image.astype(np.float32) - ref) ** 2).sum(-1)[mask].mean())

    def gain(self, task: str, camera: str, corrected: np.ndarray, before: np.ndarray) -> float:
        """The share of ``before``'s mismatch that ``corrected`` removes (< 0: it adds)."""
        old = self.mismatch(task, camera, before)
        return 1.0 - self.mismatch(task, camera, corrected) / old if old > 0 else 0.0

    def noise(self, task: str, camera: str) -> float:
        """The reference's own noise level (grey levels), computed once."""
        key = (task, camera)
        if key not in self._noise:
            self._noise[key] = noise_level(self.get(task, camera)[0])
        return self._noise[key]

    def alignment_error(self, task: str, camera: str, image: np.ndarray) -> float:
        """The median absolute grey-level difference to the reference over its mask: robust to the arm,
        which covers a minority of a fixed camera's view, not to a moved camera."""
        ref, mask = self.get(task, camera)
        diff = np.abs(image.astype(np.float32).mean(-1) - ref.astype(np.float32).mean(-1))
        return float(np.median(diff[mask]))

    def fill(self, task: str, camera: str, how: str) -> np.ndarray:
        """The (S, S, 3) uint8 image whose pixels stand in for those a warped view did not see: the
        reference's (``how`` = "reference") or black."""
        ref, _ = self.get(task, camera)
        return ref if how == "reference" else np.zeros_like(ref)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The references as the tensors of ``view.safetensors`` (module doc)."""
        out = {}
        for task, refs in self.images.items():
            for camera, image in refs.items():
                out[f"{task}/{camera}/reference"] = torch.from_numpy(image)
                out[f"{task}/{camera}/mask"] = torch.from_numpy(self.masks[task][camera].astype(np.uint8))
        return out

    @classmethod
    def from_tensors(
        cls,
        tensors: Mapping[str, torch.Tensor],
        tasks: list[str],
        cameras: tuple[str, ...],
        fovy,
        source: str,
    ) -> References:
        """The references of :meth:`tensors` read back; a missing one is a ``ValueError`` naming
        ``source`` (the file)."""
        try:
            images = {t: {c: tensors[f"{t}/{c}/reference"].numpy() for c in cameras} for t in tasks}
            masks = {t: {c: tensors[f"{t}/{c}/mask"].numpy() for c in cameras} for t in tasks}
        except KeyError as err:
            raise ValueError(f"{source} lacks {err}") from err
        return cls(images, masks, fovy, cameras)
