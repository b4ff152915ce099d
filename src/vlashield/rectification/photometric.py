"""Undoing a change of light: a gain, offset and gamma matched to the reference, and sensor noise.

**Light.** A dimmer, flatter or differently exposed camera maps each grey level x of what it would show
nominally to ``gain * 255 (x / 255) ** gamma + offset`` (brightness: the gain; contrast: a gain with the
offset that keeps the mean; gamma: the exponent; all three at once). :func:`fit_light` finds the map that
best turns the reference into the observed image over the reference's mask: gamma on a geometric grid,
gain and offset by least squares for each (:class:`Light`); :meth:`Light.undo` inverts it.

**Noise.** ``skimage.restoration.estimate_sigma`` (the wavelet median-absolute-deviation estimate) gives an
image's noise level; OpenCV's non-local means (``cv2.fastNlMeansDenoisingColored``, filter strength
``h`` = ``strength`` x that level) takes it out.

All images are (S, S, 3) uint8 and levels in grey levels (0-255).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from skimage.restoration import estimate_sigma

__all__ = ["Light", "denoise", "fit_light", "noise_level"]

GAMMAS = np.geomspace(1 / 3, 3.0, 41)  # the exponents looked for (about 5.6% apart)


@dataclass(frozen=True)
class Light:
    """The map ``gain * 255 (x / 255) ** gamma + offset`` from the nominal grey level x to the observed."""

    gain: float = 1.0
    offset: float = 0.0
    gamma: float = 1.0

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The nominal ``image`` as this light shows it, float32 grey levels."""
        x = image.astype(np.float32) / 255.0
        return (self.gain * 255.0 * x**self.gamma + self.offset).astype(np.float32)

    def undo(self, image: np.ndarray) -> np.ndarray:
        """An observed (S, S, 3) uint8 image mapped back to the nominal light (levels the light clipped
        stay clipped), uint8."""
        x = (image.astype(np.float32) - self.offset) / (self.gain * 255.0)
        return np.clip(np.rint(255.0 * np.clip(x, 0.0, 1.0) ** (1.0 / self.gamma)), 0, 255).astype(np.uint8)

    def departs(self, gain: float, offset: float, gamma: float) -> bool:
        """Whether this light differs from the nominal by more than ``gain`` (relative), ``offset`` (grey
        levels) or ``gamma`` (relative)."""
        return abs(self.gain - 1) > gain or abs(self.offset) > offset or abs(self.gamma - 1) > gamma

    def describe(self) -> str:
        return f"gain {self.gain:.2f} offset {self.offset:.1f} gamma {self.gamma:.2f}"


def fit_light(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> Light:
    """The :class:`Light` (gain > 0) that maps ``reference`` closest to ``image`` over ``mask`` ((S, S)
    bool): least squares over every masked pixel and channel."""
    if image.shape != reference.shape:
        raise ValueError(f"image {image.shape} does not match the reference's {reference.shape}")
    if not mask.any():
        raise ValueError("the reference's mask keeps no pixel")
    obs = image[mask].astype(np.float64).ravel()
    ref = reference[mask].astype(np.float64).ravel() / 255.0
    u = 255.0 * ref[None, :] ** GAMMAS[:, None]  # (gammas, pixels): the reference under each gamma
    du = u - u.mean(1, keepdims=True)
    gain = (du @ (obs - obs.mean())) / np.maximum((du**2).sum(1), 1e-9)  # least squares, per gamma
    offset = obs.mean() - gain * u.mean(1)
    error = ((gain[:, None] * u + offset[:, None] - obs[None, :]) ** 2).mean(1)
    error[gain <= 0.05] = np.inf  # no light maps the reference to this: it is not a change of light
    if not np.isfinite(error).any():
        return Light()
    best = int(np.argmin(error))
    return Light(float(gain[best]), float(offset[best]), float(GAMMAS[best]))


def noise_level(image: np.ndarray) -> float:
    """The noise's standard deviation in ``image`` (grey levels), averaged over the channels."""
    return float(estimate_sigma(image.astype(np.float32), channel_axis=-1, average_sigmas=True))


def denoise(image: np.ndarray, level: float, strength: float) -> np.ndarray:
    """``image`` denoised by non-local means at filter strength ``strength`` x ``level`` (its noise, grey
    levels): 3 px patches, 9 px search windows. uint8 -> uint8."""
    h = float(strength * level)
    return cv2.fastNlMeansDenoisingColored(np.ascontiguousarray(image), None, h, h, 3, 9)
