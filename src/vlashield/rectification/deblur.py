"""Undoing a Gaussian blur of a camera image: estimate its sigma against a reference, deconvolve it.

A blur this strong (sigma 12 px on a 96 px image) keeps only the lowest spatial frequencies: the Gaussian's
response exp(-2 pi^2 sigma^2 f^2) is 0.73, 0.29 and 0.06 at 1, 2 and 3 cycles per image, under the
uint8 rounding noise above. A Wiener filter g / (g^2 + nsr) lifts those back to nearly their size and lets
the rest go, which gives back the coarse layout (where the arm, the object and the fixture are) and none
of the detail; that is what the embedded benchmark's policy needs (docs/correction.md has the probe).

All images are (S, S, 3) uint8; sigma is in pixels.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import scipy.fft
from scipy.ndimage import gaussian_filter, laplace

__all__ = [
    "detail",
    "estimate_sigma",
    "gaussian_blur",
    "halfway_detail",
    "mask_interior",
    "spectral_sigma",
    "wiener_deblur",
]


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """(S, S, 3) image blurred over its spatial axes, as float32 grey levels."""
    return gaussian_filter(image.astype(np.float32), (sigma, sigma, 0))


def detail(image: np.ndarray) -> float:
    """Mean squared Laplacian of the grey image (grey levels^2): large for a sharp image, ~0 when blurred."""
    return float(np.mean(laplace(image.astype(np.float32).mean(-1)) ** 2))


def halfway_detail(sharp: np.ndarray, sigma: float) -> float:
    """The detail halfway (geometrically) between ``sharp`` and ``sharp`` blurred by ``sigma`` px and
    rounded to grey levels: an image of the same camera with more is taken as sharp."""
    return math.sqrt(detail(sharp) * detail(np.rint(gaussian_blur(sharp, sigma))))


def _best_sigma(error, max_sigma: float, step: float) -> float:
    """The sigma in 0, step, ..., max_sigma with the least ``error(sigma)``."""
    sigmas = np.arange(0.0, max_sigma + step / 2, step)
    return float(sigmas[int(np.argmin([error(s) for s in sigmas]))])


def estimate_sigma(
    image: np.ndarray, reference: np.ndarray, mask: np.ndarray, max_sigma: float, step: float = 0.5
) -> float:
    """The sigma in 0, step, ..., max_sigma whose blur of the (sharp) ``reference`` best matches ``image``
    over the interior of ``mask`` ((S, S) bool, :func:`mask_interior`): least mean squared error, in grey
    levels."""
    if image.shape != reference.shape:
        raise ValueError(f"image {image.shape} does not match the reference's {reference.shape}")
    if not mask.any():
        raise ValueError("the reference's mask keeps no pixel")
    obs, keep = image.astype(np.float32), mask_interior(mask, max_sigma)
    return _best_sigma(
        lambda s: float(((gaussian_blur(reference, s) - obs) ** 2).sum(-1)[keep].mean()), max_sigma, step
    )


@lru_cache(maxsize=8)
def _rings(size: int, max_frequency: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For (size, size) spectra: the 2-D Hann window, each frequency's ring (its integer radius in cycles
    per image, raveled), the rings 1, 2, ... below ``max_frequency`` cycles per pixel and their sizes."""
    window = np.hanning(size)[:, None] * np.hanning(size)[None, :]
    fy, fx = np.meshgrid(np.fft.fftfreq(size), np.fft.fftfreq(size), indexing="ij")
    ring = np.rint(np.hypot(fy, fx) * size).astype(int).ravel()
    rings = np.arange(1, size // 2)
    rings = rings[rings / size < max_frequency]
    return window, ring, rings, np.bincount(ring)[rings]


def _radial_power(image: np.ndarray, max_frequency: float) -> np.ndarray:
    """The (S, S, 3) image's grey Hann-windowed power spectrum averaged over the rings of integer radius 1,
    2, ... (cycles per image) below ``max_frequency`` cycles per pixel. Shifting the scene leaves it
    (nearly) as it is."""
    grey = image.astype(np.float64).mean(-1)
    window, ring, rings, counts = _rings(grey.shape[0], max_frequency)
    power = np.abs(np.fft.fft2((grey - grey.mean()) * window)) ** 2
    return np.bincount(ring, power.ravel())[rings] / counts


def spectral_sigma(
    image: np.ndarray, sharp: np.ndarray, max_sigma: float, step: float = 0.5, max_frequency: float = 0.25
) -> float:
    """The sigma in 0, step, ..., max_sigma whose blur of ``sharp`` (an earlier image of the same camera,
    the scene since moved a little) has the ring power spectrum closest to ``image``'s: least squared log
    error over frequencies below ``max_frequency`` cycles per pixel. Unlike :func:`estimate_sigma` it
    needs no pixel-aligned reference (a wrist camera moves between chunks)."""
    if image.shape != sharp.shape:
        raise ValueError(f"image {image.shape} does not match the sharp image's {sharp.shape}")

    def log_power(x: np.ndarray) -> np.ndarray:
        return np.log(_radial_power(x, max_frequency) + 1e-3)

    observed = log_power(image)
    return _best_sigma(
        lambda s: float(((observed - log_power(np.rint(gaussian_blur(sharp, s)))) ** 2).sum()),
        max_sigma,
        step,
    )


def mask_interior(mask: np.ndarray, reach: float, min_share: float = 0.02) -> np.ndarray:
    """The pixels of ``mask`` ((S, S) bool) whose Gaussian neighbourhood of sigma ``reach`` px lies at least
    99% inside it: outside the mask the reference does not know the scene (it changes with the layout),
    and a blur carries that unknown into the masked pixels near the edge, the more the larger the blur.
    Where fewer than ``min_share`` of the pixels qualify, of reach / 2, then / 4, then the whole mask.
    (Over the whole mask, LIBERO's wrist camera, whose mask keeps a third of the view, had its 12 px blur
    estimated at 13.5-16 px.)"""
    inside = mask.astype(np.float32)
    for sigma in (reach, reach / 2, reach / 4):
        keep = mask & (gaussian_filter(inside, sigma) >= 0.99)
        if keep.mean() >= min_share:
            return keep
    return mask


@lru_cache(maxsize=64)
def _wiener_filter(sigma: float, height: int, width: int, nsr: float) -> np.ndarray:
    """(height, width // 2 + 1) float32 response g / (g^2 + nsr) of the Wiener filter of a Gaussian blur,
    on the frequencies of a real FFT."""
    fy, fx = np.fft.fftfreq(height)[:, None], np.fft.rfftfreq(width)[None, :]
    g = np.exp(-2 * np.pi**2 * sigma**2 * (fx**2 + fy**2))
    return (g / (g**2 + nsr)).astype(np.float32)


def wiener_deblur(image: np.ndarray, sigma: float, nsr: float) -> np.ndarray:
    """``image`` deconvolved of a Gaussian blur of ``sigma`` px with noise-to-signal ratio ``nsr``; the
    image is reflect-padded by 3 sigma (at most the image size - 1) so its borders do not wrap around."""
    height, width = image.shape[:2]
    pad = min(int(np.ceil(3 * sigma)), height - 1, width - 1)
    padded = np.pad(image.astype(np.float32), ((pad, pad), (pad, pad), (0, 0)), mode="reflect")
    shape = padded.shape[:2]
    response = _wiener_filter(float(sigma), *shape, float(nsr))
    out = scipy.fft.irfft2(scipy.fft.rfft2(padded, axes=(0, 1)) * response[..., None], s=shape, axes=(0, 1))
    return np.clip(np.rint(out[pad : pad + height, pad : pad + width]), 0, 255).astype(np.uint8)
