"""Undoing a blur of a camera image: its point-spread function estimated against a reference, then a Wiener
deconvolution.

A blur is one of three parametric point-spread functions (:class:`Blur`): a Gaussian (``size`` = sigma px;
scattering, a soft focus), a disk (``size`` = radius px; an out-of-focus lens) or a straight line at an
angle (``size`` = length px; a camera moving while its shutter is open). :func:`estimate_blur` blurs the
sharp reference with every candidate of every family and keeps the one closest to the observed image over
the interior of the reference's mask (least mean squared error); the caller judges whether that model
explains the image at all (``explained``: the share of the mismatch it removes). The kernels are built
here by supersampled rasterisation, not by the calls any perturbation uses.

A strong blur keeps only the lowest spatial frequencies (a Gaussian of sigma 12 px on a 96 px image passes
0.73, 0.29 and 0.06 of 1, 2 and 3 cycles per image, under the uint8 rounding noise above). A Wiener filter
H* / (|H|^2 + nsr) lifts those back to nearly their size and lets the rest go: it gives back the coarse
layout (where the arm, the object and the fixture are) and none of the detail. The noise-to-signal ratio
grows with the image's estimated noise (noise-aware). Hand-written rather than
``skimage.restoration.wiener``: the same filter, but skimage recomputes the transfer function per call and
channel (17 ms per 96 px image against 0.4 ms here with the filter cached per PSF and size; the shield
deblurs every chunk's images, benchmarks/rectifier_probes.py measures both).

All images are (S, S, 3) uint8; sizes in pixels, angles in degrees counter-clockwise from the image's x
axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import scipy.fft
from scipy.ndimage import gaussian_filter, laplace

__all__ = [
    "BLUR_KINDS",
    "Blur",
    "candidates",
    "convolve",
    "detail",
    "estimate_blur",
    "halfway_detail",
    "mask_interior",
    "neighbours",
    "spectral_sigma",
    "wiener_deconvolve",
]

BLUR_KINDS = ("gaussian", "disk", "line")
_SUPERSAMPLE = 8  # kernel pixels are averaged over 8 x 8 sub-pixel samples


@dataclass(frozen=True)
class Blur:
    """A point-spread function: ``kind`` in :data:`BLUR_KINDS`, ``size`` (sigma, radius or length px),
    ``degrees`` (a line's direction)."""

    kind: str
    size: float
    degrees: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in BLUR_KINDS or not self.size > 0:
            raise ValueError(f"a blur is one of {BLUR_KINDS} with size > 0, got {self.kind!r} {self.size}")

    @property
    def spread(self) -> float:
        """The PSF's standard deviation along its widest axis (px): sigma, r / 2, L / sqrt(12)."""
        return {"gaussian": 1.0, "disk": 0.5, "line": 1 / math.sqrt(12)}[self.kind] * self.size

    def kernel(self) -> np.ndarray:
        """(K, K) float32 kernel summing to 1, K odd."""
        return _kernel(self.kind, round(self.size, 3), round(self.degrees % 180.0, 3))

    def describe(self) -> str:
        angle = f" at {self.degrees:g} deg" if self.kind == "line" else ""
        return f"{self.kind} {self.size:g} px{angle}"


@lru_cache(maxsize=512)
def _kernel(kind: str, size: float, degrees: float) -> np.ndarray:
    if kind == "gaussian":
        reach = max(1, math.ceil(4 * size))
        g = cv2.getGaussianKernel(2 * reach + 1, size, cv2.CV_32F)
        return (g @ g.T).astype(np.float32)
    reach = max(1, math.ceil(size if kind == "disk" else size / 2))
    n = 2 * reach + 1
    sub = (np.arange(n * _SUPERSAMPLE) + 0.5) / _SUPERSAMPLE - n / 2  # sub-pixel centres, kernel centre 0
    yy, xx = np.meshgrid(sub, sub, indexing="ij")
    if kind == "disk":
        inside = (np.hypot(yy, xx) <= size).astype(np.float32)
    else:  # a segment of the given length, one pixel wide
        c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
        along, across = xx * c - yy * s, xx * s + yy * c  # image rows grow downwards
        inside = ((np.abs(along) <= size / 2) & (np.abs(across) <= 0.5)).astype(np.float32)
    kernel = inside.reshape(n, _SUPERSAMPLE, n, _SUPERSAMPLE).mean((1, 3))
    return (kernel / kernel.sum()).astype(np.float32)


def convolve(image: np.ndarray, blur: Blur) -> np.ndarray:
    """(S, S, C) image convolved with ``blur``'s kernel over its spatial axes (reflected borders), float32.
    Every kernel here is point-symmetric, so OpenCV's correlation is the convolution."""
    return cv2.filter2D(image.astype(np.float32), -1, blur.kernel(), borderType=cv2.BORDER_REFLECT)


def detail(image: np.ndarray) -> float:
    """Mean squared Laplacian of the grey image (grey levels^2): large for a sharp image, ~0 when blurred."""
    return float(np.mean(laplace(image.astype(np.float32).mean(-1)) ** 2))


def halfway_detail(sharp: np.ndarray, blur: Blur) -> float:
    """The detail halfway (geometrically) between ``sharp`` and ``sharp`` blurred by ``blur`` and rounded
    to grey levels: an image of the same camera with more is taken as sharp."""
    return math.sqrt(detail(sharp) * detail(np.rint(convolve(sharp, blur))))


def candidates(max_spread: float) -> list[Blur]:
    """The coarse grid of blurs looked for, up to a spread of ``max_spread`` px: Gaussians in 1 px steps,
    disks in 2 px steps, lines in 4 px steps at every 15 degrees (:func:`estimate_blur` refines the best)."""
    out = [Blur("gaussian", float(s)) for s in np.arange(1.0, max_spread + 0.5, 1.0)]
    out += [Blur("disk", float(r)) for r in range(2, int(2 * max_spread) + 1, 2)]
    lengths = range(4, int(math.sqrt(12) * max_spread) + 1, 4)
    out += [Blur("line", float(n), float(a)) for n in lengths for a in range(0, 180, 15)]
    return out


def neighbours(blur: Blur) -> list[Blur]:
    """The fine grid about a coarse candidate: sigma +-0.5 px, radius +-1 px, or length +-1..3 px with the
    direction +-7.5 degrees in 2.5 degree steps."""
    if blur.kind == "gaussian":
        sizes, angles = [blur.size - 0.5, blur.size + 0.5], [0.0]
    elif blur.kind == "disk":
        sizes, angles = [blur.size - 1, blur.size + 1], [0.0]
    else:
        sizes = [blur.size + d for d in (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0)]
        angles = [float(blur.degrees + d) for d in np.arange(-7.5, 7.6, 2.5)]
    near = [Blur(blur.kind, s, a) for s in sizes for a in angles if s > 0]
    return [b for b in near if b != blur]


def estimate_blur(
    image: np.ndarray, reference: np.ndarray, mask: np.ndarray, max_spread: float, kinds=BLUR_KINDS
) -> tuple[Blur | None, float]:
    """The blur of ``kinds`` (spread up to ``max_spread`` px) whose blur of the (sharp) ``reference`` best
    matches ``image`` over the interior of ``mask`` ((S, S) bool, :func:`mask_interior`), and the share of
    the unblurred mismatch it explains (1 - its mean squared error / the reference's own; <= 0: none).
    None where no blur beats the reference as it is."""
    if image.shape != reference.shape:
        raise ValueError(f"image {image.shape} does not match the reference's {reference.shape}")
    if not mask.any():
        raise ValueError("the reference's mask keeps no pixel")
    obs, keep = image.astype(np.float32), mask_interior(mask, max_spread)

    def error(blur: Blur | None) -> float:
        model = reference.astype(np.float32) if blur is None else convolve(reference, blur)
        return float(((model - obs) ** 2).sum(-1)[keep].mean())

    scored = [(error(b), b) for b in candidates(max_spread) if b.kind in kinds]
    best_error, best = min(scored, key=lambda eb: eb[0])
    best_error, best = min(
        [(error(b), b) for b in neighbours(best)] + [(best_error, best)], key=lambda eb: eb[0]
    )
    plain = error(None)
    if best_error >= plain:
        return None, 0.0
    return best, 1.0 - best_error / plain if plain > 0 else 0.0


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
    """The Gaussian sigma in 0, step, ..., max_sigma whose blur of ``sharp`` (an earlier image of the same
    camera, the scene since moved a little) has the ring power spectrum closest to ``image``'s: least
    squared log error over frequencies below ``max_frequency`` cycles per pixel. Unlike
    :func:`estimate_blur` it needs no pixel-aligned reference (a wrist camera moves between chunks)."""
    if image.shape != sharp.shape:
        raise ValueError(f"image {image.shape} does not match the sharp image's {sharp.shape}")

    def log_power(x: np.ndarray) -> np.ndarray:
        return np.log(_radial_power(x, max_frequency) + 1e-3)

    observed = log_power(image)
    sigmas = np.arange(0.0, max_sigma + step / 2, step)
    errors = [
        float(
            ((observed - log_power(np.rint(gaussian_filter(sharp.astype(np.float32), (s, s, 0))))) ** 2).sum()
        )
        for s in sigmas
    ]
    return float(sigmas[int(np.argmin(errors))])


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
def _wiener_filter(blur: Blur, height: int, width: int, nsr: float) -> np.ndarray:
    """(height, width // 2 + 1) complex64 Wiener filter H* / (|H|^2 + nsr) of ``blur`` on the frequencies
    of a real FFT (the kernel centred on pixel 0, so the filter adds no shift)."""
    kernel = blur.kernel()
    k = kernel.shape[0]
    padded = np.zeros((height, width), np.float32)
    padded[:k, :k] = kernel
    padded = np.roll(padded, (-(k // 2), -(k // 2)), axis=(0, 1))
    h = scipy.fft.rfft2(padded)
    return (np.conj(h) / (np.abs(h) ** 2 + nsr)).astype(np.complex64)


def wiener_deconvolve(image: np.ndarray, blur: Blur, nsr: float) -> np.ndarray:
    """``image`` deconvolved of ``blur`` with noise-to-signal ratio ``nsr``; reflect-padded by the kernel's
    reach (at most the image size - 1) so its borders do not wrap around. (S, S, 3) uint8 -> the same."""
    height, width = image.shape[:2]
    reach = blur.kernel().shape[0] // 2
    pad = min(reach, height - 1, width - 1)
    padded = np.pad(image.astype(np.float32), ((pad, pad), (pad, pad), (0, 0)), mode="reflect")
    shape = padded.shape[:2]
    response = _wiener_filter(blur, *shape, float(nsr))
    out = scipy.fft.irfft2(scipy.fft.rfft2(padded, axes=(0, 1)) * response[..., None], s=shape, axes=(0, 1))
    return np.clip(np.rint(out[pad : pad + height, pad : pad + width]), 0, 255).astype(np.uint8)
