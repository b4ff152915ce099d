"""View rectification: undo what happened to a camera's images (light, noise, blur, a turn), estimated from
the episode's first image against the camera's nominal view, and only where a model explains it.

The episode's first image (taken at the task's standard initial pose) is compared with a **reference**: the
per-pixel median of nominal first images over fitting seeds, masked to the pixels whose spread across those
layouts stays under ``mask_std`` grey levels (what moves with the layout, e.g. the object, is left out).
:meth:`ViewRectifier.calibrate` then tries, in order, on the cameras ``blur_cameras`` (every camera the
policy sees, by default):

1. **light** (:mod:`vlashield.rectification.photometric`): the gain, offset and gamma that map the
   reference onto the image; considered where they depart from the nominal by more than ``light_departs``;
2. **noise**: an estimated noise level above the reference's by more than ``min_noise`` grey levels is
   taken out by non-local means;
3. **blur** (:mod:`vlashield.rectification.deblur`): looked for only where the image holds less detail than
   the reference blurred by ``min_sigma``; the Gaussian, disk or line point-spread function whose blur of
   the reference best matches the image over the mask's interior, kept when it explains at least
   ``min_explained`` of the mismatch and spreads more than ``min_sigma`` px; every later image of the camera
   that holds less detail than halfway between the reference and its blurred version is Wiener-deconvolved
   (a noise-aware ratio), so a blur that comes and goes leaves the sharp images alone;

and, on the cameras ``cameras`` (those mounted on a moving body, by default),

4. **a turn**: a camera whose pose change is a pure rotation R (a knocked wrist mount) sees the scene through
   the homography K R K^-1. The rotation (angles about the camera's x, y and z axes, radians) minimises the
   masked squared photometric error: a coarse grid over the three angles at Gaussian blur sigma 4 px, then
   Adam from the ``refine`` best grid points at sigma 4, 2 and 1 px, on images area-downsampled to at most
   ``work_size`` px. Above ``min_degrees`` every image of the episode from that camera is warped back
   through R; pixels the turned view did not see are filled from the reference (``fill``).

**Every correction must earn its place**: it is kept only when the corrected image is closer to the
reference than the image it was given, by at least ``min_gain`` of the masked mean squared error (the
fit-quality test; chosen on probe seeds, benchmarks/rectifier_probes.py). What fails a test, or what no
model describes (an occluder, a smear, JPEG blocks), passes untouched, and ``calibrate``'s ``notes`` say why.

A blur that begins later (``onset_ratio`` > 0; off by default) is looked for at every chunk: a camera's
image that keeps less than ``onset_ratio`` of the detail of its last sharp image is taken as blurred, its
Gaussian sigma matched on ring power spectra against that image (the scene moved since, a wrist camera
most), and it is deblurred from then on (:meth:`ViewRectifier.onset`).

What it cannot do: a camera that also moved (the benchmark's corner camera orbits the workspace under
``camera_shift``) shows parallax that no homography undoes (docs/correction.md has the measurement), and
images that do not look like the reference at reset (another initial pose) give no reliable estimate; the
tests keep such cameras as they are. A strong blur gives back the coarse layout, not the detail.

Saved as ``DIR/view.json`` (config, per turned camera the field of view) and ``DIR/view.safetensors``
(``<task>/<camera>/reference`` (H, W, 3) uint8 and ``.../mask`` (H, W) uint8, for every watched camera).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter

from vlashield import seeds
from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.policies.base import SitePolicy
from vlashield.rectification.deblur import (
    BLUR_KINDS,
    Blur,
    detail,
    estimate_blur,
    halfway_detail,
    spectral_sigma,
    wiener_deconvolve,
)
from vlashield.rectification.photometric import Light, denoise, fit_light, noise_level

__all__ = [
    "CameraFix",
    "RectifiedImages",
    "ViewConfig",
    "ViewEpisode",
    "ViewRectifier",
    "ViewStep",
    "fit_summary",
    "fit_view",
    "rotation_matrix",
    "warp_rotation",
]

SCHEMA = "vlashield.view"


@dataclass
class ViewConfig:
    # the cameras whose turn is undone; None: those of the policy's that ride a moving body (fit_view)
    cameras: tuple[str, ...] | None = None
    # nominal first images from seeds fit_seed .. fit_seed + fit_episodes - 1
    fit_seed: int = seeds.VIEW_FIT.first
    fit_episodes: int = 12
    mask_std: float = 8.0  # grey levels: reference pixels that vary more across layouts are ignored
    min_degrees: float = 3.0  # a camera turned by less is left as it is (checked: benchmarks/view_probes.py)
    # the pixels a turned-back (or re-aligned) view did not see: "reference" (the reference's pixels) or
    # "black" (chosen on probe seeds: benchmarks/view_probes.py)
    fill: str = "reference"
    grid_degrees: float = 20.0  # the coarse grid spans +- this about each axis (5 points per axis)
    refine: int = 2  # grid points refined by Adam
    iterations: int = 50  # Adam steps per blur level
    work_size: int = 96  # px: a turn is estimated on images area-downsampled to at most this size
    # the cameras whose light, noise and blur are undone; None: all the policy's
    blur_cameras: tuple[str, ...] | None = None
    blur_kinds: tuple[str, ...] = BLUR_KINDS  # the point-spread functions looked for
    min_sigma: float = 2.0  # px: a camera blurred by a PSF of less spread is left as it is
    max_sigma: float = 16.0  # px: the largest spread looked for (both: benchmarks/view_probes.py)
    min_explained: float = 0.5  # a blur model must explain this share of the mismatch with the reference
    # the Wiener filter's noise-to-signal ratios tried, none below the image's own (the one that restores
    # the first image best is kept: the least, for a Gaussian blur); the least chosen on probe seeds
    # (benchmarks/view_probes.py, docs/correction.md; 1e-3 until the probe was re-run with 40 episodes per
    # task); larger ones damp the ringing of disks and lines, whose transfer functions cross zero
    wiener_nsrs: tuple[float, ...] = (3e-5, 1e-2, 3e-2)
    light: bool = True  # undo a change of light (gain, offset, gamma)
    light_departs: tuple[float, float, float] = (0.1, 10.0, 0.15)  # gain (rel.), offset (grey), gamma (rel.)
    min_noise: float = 4.0  # grey levels above the reference's noise level before noise is taken out
    denoise_strength: float = 1.0  # non-local means' h, in units of the estimated noise level
    # the fit-quality test: a correction is kept when it cuts the masked mean squared error to the
    # reference by at least this share (chosen on probe seeds: benchmarks/rectifier_probes.py)
    min_gain: float = 0.2
    # a blur that begins after the first step: looked for where a chunk's image keeps less than this share
    # of its camera's last sharp detail (0: off; what nominal and blurred images keep: docs/correction.md)
    onset_ratio: float = 0.0
    # a knock mid-episode: a restored camera that is not turned back (a fixed one) whose chunk image lies
    # further from its reference than this many times its first image did is re-aligned (0: off)
    knock_ratio: float = 0.0

    @property
    def watched(self) -> tuple[str, ...]:
        """Every camera with a reference: the turned and the restored ones."""
        return tuple(dict.fromkeys((*(self.cameras or ()), *(self.blur_cameras or ()))))

    def validate(self) -> None:
        if not self.watched:
            raise ValueError("ViewConfig.cameras and blur_cameras name no camera")
        if self.fit_episodes < 2 or self.refine < 1 or self.iterations < 1 or self.work_size < 16:
            raise ValueError("fit_episodes must be >= 2, refine and iterations >= 1, work_size >= 16 px")
        if self.min_degrees < 0 or self.mask_std <= 0 or self.grid_degrees <= 0:
            raise ValueError("min_degrees must be >= 0, mask_std and grid_degrees > 0")
        if self.fill not in ("reference", "black"):
            raise ValueError(f"fill must be 'reference' or 'black', got {self.fill!r}")
        if not 0 <= self.min_sigma < self.max_sigma or not self.wiener_nsrs or min(self.wiener_nsrs) <= 0:
            raise ValueError("need 0 <= min_sigma < max_sigma and wiener_nsrs all > 0")
        unknown = sorted(set(self.blur_kinds) - set(BLUR_KINDS))
        if unknown or not self.blur_kinds:
            raise ValueError(f"blur_kinds must name some of {BLUR_KINDS}, got {list(self.blur_kinds)}")
        if not 0 <= self.min_gain < 1 or not 0 <= self.min_explained < 1:
            raise ValueError("min_gain and min_explained must be in [0, 1)")
        if self.min_noise < 0 or self.denoise_strength <= 0 or min(self.light_departs) < 0:
            raise ValueError("min_noise and light_departs must be >= 0, denoise_strength > 0")
        if not 0 <= self.onset_ratio < 1:
            raise ValueError(f"onset_ratio must be in [0, 1), got {self.onset_ratio}")
        if self.knock_ratio and self.knock_ratio <= 1:
            raise ValueError(f"knock_ratio must be 0 (off) or > 1, got {self.knock_ratio}")


@dataclass(frozen=True)
class CameraFix:
    """What to undo in one camera's images this episode, in this order: light, noise, blur, turn."""

    angles: np.ndarray | None = None  # (3,) rad: the turn back (None: not turned)
    blur: Blur | None = None  # the point-spread function (None: not blurred)
    sharp_detail: float = 0.0  # an image with more detail (:func:`detail`) than this is taken as sharp
    nsr: float = 1e-3  # the Wiener filter's noise-to-signal ratio for this camera
    light: Light | None = None  # the change of light (None: nominal)
    noise: float | None = None  # grey levels: the noise taken out (None: nominal)
    gains: tuple[tuple[str, float], ...] = ()  # (correction, share of the mismatch it removed), in order
    homography: np.ndarray | None = None  # (3, 3): a knocked fixed camera's view mapped back (knock_ratio)

    def describe(self) -> dict[str, Any]:
        """For the trace: what was found, in words and numbers."""
        out: dict[str, Any] = {}
        if self.light is not None:
            out["light"] = self.light.describe()
        if self.noise is not None:
            out["noise"] = round(self.noise, 1)
        if self.blur is not None:
            out["blur"] = self.blur.describe()
        if self.angles is not None:
            out["degrees"] = np.degrees(self.angles).round(2).tolist()
        if self.homography is not None:
            out["knock"] = np.round(self.homography, 4).tolist()
        if self.gains:
            out["gains"] = {kind: round(gain, 3) for kind, gain in self.gains}
        return out


@dataclass
class ViewEpisode:
    """One episode's rectification state (:meth:`ViewRectifier.observe`); a fresh one per episode."""

    fixes: dict[str, CameraFix] | None = None  # cameras found blurred / turned (None: not looked yet)
    sharp: dict[str, tuple] = dataclasses.field(default_factory=dict)  # camera -> last sharp image, detail
    aligned: dict[str, float] = dataclasses.field(default_factory=dict)  # camera -> first alignment error


@dataclass
class ViewStep:
    """What the rectifier did at one step (:meth:`ViewRectifier.observe`): ``found`` camera ->
    :meth:`CameraFix.describe` where it looked (the first step, or a fix found now; None where it did not
    look), ``abstained`` camera -> why a model was left out (the first step), ``ms`` the time spent
    finding fixes, ``rectified`` whether the step's images were restored."""

    found: dict[str, dict[str, Any]] | None = None
    abstained: dict[str, list[str]] | None = None
    ms: float = 0.0
    rectified: bool = False


def rotation_matrix(angles: torch.Tensor) -> torch.Tensor:
    """(3,) angles about the camera's x, y, z axes (rad) -> (3, 3) R = Rz Ry Rx, differentiable."""
    (cx, cy, cz), (sx, sy, sz) = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx]).reshape(3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy]).reshape(3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one]).reshape(3, 3)
    return rz @ ry @ rx


def warp_rotation(
    image: torch.Tensor, angles: torch.Tensor, fovy_deg: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``image`` (C, S, S) seen by the same camera turned by R(angles): output pixel with ray r samples
    the input where R r projects. Returns the warped (C, S, S) image and the (S, S) bool mask of output
    pixels that fall inside the input."""
    size = image.shape[-1]
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2)  # focal length in normalised image units
    lin = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    yy, xx = torch.meshgrid(lin, lin, indexing="ij")
    rays = torch.stack([xx / f, yy / f, torch.ones_like(xx)], -1) @ rotation_matrix(angles).T
    src = rays[..., :2] / rays[..., 2:3] * f
    inside = (src.abs() <= 1).all(-1) & (rays[..., 2] > 0)
    return F.grid_sample(image[None], src[None], align_corners=False)[0], inside


def _blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """(C, S, S) blurred by a Gaussian of ``sigma`` px (the coarse-to-fine levels of the turn estimate)."""
    return torch.from_numpy(gaussian_filter(image.numpy(), (0, sigma, sigma)))


def _chw(image: np.ndarray) -> torch.Tensor:
    """(S, S, 3) uint8 -> (3, S, S) float in grey levels 0-255."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float()


class ViewRectifier:
    """``calibrate(task, images)`` -> ``{camera: CameraFix}`` of the turned or blurred cameras;
    ``rectify(task, images, fixes)`` -> the images with those fixes applied."""

    def __init__(
        self,
        config: ViewConfig,
        references: Mapping[str, Mapping[str, np.ndarray]],
        masks: Mapping[str, Mapping[str, np.ndarray]],
        fovy: Mapping[str, float],
    ):
        config.validate()
        if config.cameras is None or config.blur_cameras is None:
            raise ValueError(
                "ViewConfig.cameras and blur_cameras must name the cameras (fit_view fills in the policy's)"
            )
        missing = [c for c in config.cameras if c not in fovy]
        if missing:
            raise ValueError(f"no field of view for cameras {missing}")
        self.config, self.fovy = config, {c: float(fovy[c]) for c in config.cameras}
        self.references = {
            t: {c: np.asarray(refs[c], dtype=np.uint8) for c in config.watched}
            for t, refs in references.items()
        }
        self.masks = {t: {c: np.asarray(masks[t][c], dtype=bool) for c in config.watched} for t in references}
        self._noise: dict[tuple[str, str], float] = {}  # (task, camera) -> the reference's noise level

    @property
    def tasks(self) -> list[str]:
        return list(self.references)

    def _reference(self, task: str, camera: str) -> tuple[np.ndarray, np.ndarray]:
        if task not in self.references:
            raise ValueError(f"the view rectifier has references for tasks {self.tasks}, not {task!r}")
        return self.references[task][camera], self.masks[task][camera]

    def estimate(self, task: str, camera: str, image: np.ndarray) -> tuple[np.ndarray, float]:
        """The angles (3,) rad that turn ``image`` ((S, S, 3) uint8, this camera's) back onto its
        reference, and the masked mean squared error left ((0-1 intensities)^2 summed over channels)."""
        ref_img, ref_mask = self._reference(task, camera)
        if image.shape != ref_img.shape:
            raise ValueError(f"{camera}: image {image.shape} does not match the reference's {ref_img.shape}")
        cfg, fovy = self.config, self.fovy[camera]
        obs, ref, mask = _chw(image) / 255.0, _chw(ref_img) / 255.0, torch.from_numpy(ref_mask).float()
        if obs.shape[-1] > cfg.work_size:  # the angles do not depend on the resolution; the cost does
            obs, ref = (F.interpolate(x[None], size=cfg.work_size, mode="area")[0] for x in (obs, ref))
            mask = F.interpolate(mask[None, None], size=cfg.work_size, mode="area")[0, 0]  # pixel weights
        blurred = {s: (_blur(obs, s), _blur(ref, s)) for s in (4.0, 2.0, 1.0)}

        def loss(angles: torch.Tensor, sigma: float) -> torch.Tensor:
            o, r = blurred[sigma]
            warped, inside = warp_rotation(o, angles, fovy)
            weight = mask * inside
            return (((warped - r) ** 2).sum(0) * weight).sum() / weight.sum().clamp(min=1.0)

        span = np.radians(np.linspace(-cfg.grid_degrees, cfg.grid_degrees, 5))
        grid = [torch.tensor([a, b, c], dtype=torch.float32) for a in span for b in span for c in span]
        with torch.no_grad():
            scored = sorted(grid, key=lambda a: loss(a, 4.0).item())
        best: tuple[float, torch.Tensor] | None = None
        for start in scored[: cfg.refine]:
            angles = start.clone().requires_grad_(True)
            opt = torch.optim.Adam([angles], lr=0.02)
            for sigma in (4.0, 2.0, 1.0):
                for _ in range(cfg.iterations):
                    opt.zero_grad()
                    loss(angles, sigma).backward()
                    opt.step()
            with torch.no_grad():
                final = loss(angles, 1.0).item()
            if best is None or final < best[0]:
                best = (final, angles.detach())
        assert best is not None  # at least one grid point was refined
        return best[1].numpy().astype(np.float64), best[0]

    def estimate_blur(self, task: str, camera: str, image: np.ndarray) -> tuple[Blur | None, float]:
        """The point-spread function that blurs this camera's reference into ``image`` ((S, S, 3) uint8)
        and the share of the mismatch it explains (:func:`estimate_blur`)."""
        ref_img, ref_mask = self._reference(task, camera)
        cfg = self.config
        return estimate_blur(np.asarray(image), ref_img, ref_mask, cfg.max_sigma, cfg.blur_kinds)

    def sharp_detail(self, task: str, camera: str, blur: Blur) -> float:
        """:func:`halfway_detail` of this camera's reference: images with more are taken as sharp."""
        ref_img, _ = self._reference(task, camera)
        return halfway_detail(ref_img, blur)

    def mismatch(self, task: str, camera: str, image: np.ndarray) -> float:
        """The masked mean squared error of ``image`` to this camera's reference (grey levels^2, summed
        over channels): what the fit-quality test compares."""
        ref_img, mask = self._reference(task, camera)
        return float(((image.astype(np.float32) - ref_img) ** 2).sum(-1)[mask].mean())

    def _reference_noise(self, task: str, camera: str) -> float:
        key = (task, camera)
        if key not in self._noise:
            self._noise[key] = noise_level(self._reference(task, camera)[0])
        return self._noise[key]

    def calibrate(
        self, task: str, images: Mapping[str, np.ndarray], notes: dict[str, list[str]] | None = None
    ) -> dict[str, CameraFix]:
        """``{camera: CameraFix}`` for the watched cameras whose light, noise, blur or turn a model explains
        and whose correction passes the fit-quality test (the module doc). ``notes`` (camera -> reasons),
        where given, receives why a correction that was considered was left out."""
        fixes = {}
        for camera in self.config.watched:
            said: list[str] = []
            fix = self._calibrate_camera(task, camera, np.asarray(images[camera]), said)
            if fix is not None:
                fixes[camera] = fix
            if said and notes is not None:
                notes[camera] = said
        return fixes

    def gain(self, task: str, camera: str, corrected: np.ndarray, before: np.ndarray) -> float:
        """The share of ``before``'s mismatch (:meth:`mismatch`) that ``corrected`` removes (< 0: it adds);
        the fit-quality test keeps a correction whose gain is at least ``min_gain``."""
        old = self.mismatch(task, camera, before)
        return 1.0 - self.mismatch(task, camera, corrected) / old if old > 0 else 0.0

    def _best_combination(
        self, task: str, camera: str, image: np.ndarray, steps: Mapping[str, Any]
    ) -> tuple[tuple[str, ...], np.ndarray]:
        """Of every subset of ``steps`` (name -> image function, applied in their order), the one whose
        result is closest to the reference, and that result (the empty subset: ``image`` itself)."""
        names = list(steps)
        best: tuple[tuple[str, ...], np.ndarray, float] = ((), image, self.mismatch(task, camera, image))
        for subset in range(1, 2 ** len(names)):
            chosen = tuple(n for i, n in enumerate(names) if subset >> i & 1)
            out = image
            for name in chosen:
                out = steps[name](out)
            error = self.mismatch(task, camera, out)
            if error < best[2]:
                best = (chosen, out, error)
        return best[0], best[1]

    def _calibrate_camera(
        self, task: str, camera: str, image: np.ndarray, said: list[str]
    ) -> CameraFix | None:
        """One camera's :class:`CameraFix` (None: nothing kept); ``said`` receives what was left out."""
        cfg, gains = self.config, []
        fix: dict[str, Any] = {}
        stages = [self._light_and_noise, self._blur] if camera in (cfg.blur_cameras or ()) else []
        stages += [self._turn_back] if camera in (cfg.cameras or ()) else []
        for stage in stages:
            found, image, earned = stage(task, camera, image, said)
            fix |= found
            gains += earned
        return CameraFix(**fix, gains=tuple(gains)) if fix else None

    def _passes(
        self, task: str, camera: str, corrected: np.ndarray, before: np.ndarray, what: str, said
    ) -> bool:
        """The fit-quality test (``min_gain``), noting ``what`` in ``said`` where it fails."""
        gain = self.gain(task, camera, corrected, before)
        if gain < self.config.min_gain:
            said.append(f"{what} removes {gain:.2f} of the mismatch (< {self.config.min_gain})")
        return gain >= self.config.min_gain

    def _light_and_noise(self, task: str, camera: str, image: np.ndarray, said: list[str]):
        """Noise and light: of the corrections considered, the combination (noise first) that brings the
        image closest to the reference, kept if it passes the test. -> (fix fields, image, gains)."""
        cfg = self.config
        ref_img, mask = self._reference(task, camera)
        level, light = noise_level(image), fit_light(image, ref_img, mask) if cfg.light else Light()
        steps: dict[str, Any] = {}
        if level > self._reference_noise(task, camera) + cfg.min_noise:
            steps["noise"] = lambda x: denoise(x, level, cfg.denoise_strength)
        if light.departs(*cfg.light_departs):
            steps["light"] = light.undo
        if not steps:
            return {}, image, []
        best, restored = self._best_combination(task, camera, image, steps)
        what = {"noise": f"noise: denoising {level:.1f} grey levels", "light": f"light: {light.describe()}"}
        said += [f"{what[kind]} is not part of the closest restoration" for kind in steps if kind not in best]
        if not best or not self._passes(
            task, camera, restored, image, " + ".join(what[k] for k in best), said
        ):
            return {}, image, []
        gains, before = [], image
        for kind in best:  # each correction's gain against the image before it
            after = steps[kind](before)
            gains.append((kind, self.gain(task, camera, after, before)))
            before = after
        found = {"noise": level if "noise" in best else None, "light": light if "light" in best else None}
        return found, restored, gains

    def _blur(self, task: str, camera: str, image: np.ndarray, said: list[str]):
        """A blur (looked for where the image holds little detail), Wiener-deconvolved with the
        noise-to-signal ratio of ``wiener_nsrs`` (none below the image's own) that restores it best, kept
        if it passes the test. -> (fix fields, image, gains)."""
        cfg = self.config
        if detail(image) >= self.sharp_detail(task, camera, Blur("gaussian", max(cfg.min_sigma, 0.5))):
            return {}, image, []
        blur, explained = self.estimate_blur(task, camera, image)
        if blur is None or blur.spread <= cfg.min_sigma:
            return {}, image, []
        if explained < cfg.min_explained:
            said.append(f"blur: {blur.describe()} explains {explained:.2f} of the mismatch")
            return {}, image, []
        floor = noise_level(image) ** 2 / max(float(image.var()), 1.0)
        tried = {
            n: wiener_deconvolve(image, blur, n) for n in sorted({max(n, floor) for n in cfg.wiener_nsrs})
        }
        nsr = max(tried, key=lambda n: self.gain(task, camera, tried[n], image))
        if not self._passes(task, camera, tried[nsr], image, f"blur: {blur.describe()} (nsr {nsr:g})", said):
            return {}, image, []
        found = {"blur": blur, "nsr": nsr, "sharp_detail": self.sharp_detail(task, camera, blur)}
        return found, tried[nsr], [("blur", self.gain(task, camera, tried[nsr], image))]

    def _turn_back(self, task: str, camera: str, image: np.ndarray, said: list[str]):
        """A turn of more than ``min_degrees``, kept if turning back passes the test. -> (fields, image,
        gains)."""
        angles, _ = self.estimate(task, camera, image)
        degrees = np.degrees(angles)
        if np.abs(degrees).max() <= self.config.min_degrees:
            return {}, image, []
        back = self._turn(task, camera, image, angles)
        if not self._passes(task, camera, back, image, f"turn: {degrees.round(1).tolist()} deg", said):
            return {}, image, []
        return {"angles": angles}, back, [("turn", self.gain(task, camera, back, image))]

    def onset(
        self, images: Mapping[str, np.ndarray], fixes: Mapping[str, CameraFix], sharp: dict[str, tuple]
    ) -> dict[str, CameraFix]:
        """The blur cameras without a blur in ``fixes`` whose image holds less than ``onset_ratio`` of the
        detail of their last sharp image (``sharp``: camera -> (image, detail), updated in place with every
        image that is not such a drop), with their Gaussian blur estimated against that image
        (:func:`spectral_sigma`): a blur that began after the first step. Call it on the steps a chunk is
        computed; ``sharp`` starts empty each episode."""
        cfg, found = self.config, {}
        for camera in cfg.blur_cameras or ():
            old = fixes.get(camera)
            if old is not None and old.blur is not None:
                continue
            image = np.asarray(images[camera])
            now, last = detail(image), sharp.get(camera)
            if last is not None and now < cfg.onset_ratio * last[1]:
                sigma = spectral_sigma(image, last[0], cfg.max_sigma)
                if sigma > cfg.min_sigma:
                    blur = Blur("gaussian", sigma)
                    base = old or CameraFix()
                    found[camera] = dataclasses.replace(
                        base, blur=blur, nsr=min(cfg.wiener_nsrs), sharp_detail=halfway_detail(last[0], blur)
                    )
                    continue
            sharp[camera] = (image, now)
        return found

    def knock(
        self,
        task: str,
        images: Mapping[str, np.ndarray],
        fixes: Mapping[str, CameraFix],
        seen: dict[str, float],
    ) -> dict[str, CameraFix]:
        """The fixed cameras (restored, not turned back) whose image, as ``fixes`` restore it, lies further
        from the reference than ``knock_ratio`` times it did at their first chunk (``seen``: camera ->
        that alignment error, :meth:`alignment_error`, filled in place; starts empty each episode),
        re-aligned by a homography (OpenCV's ECC over the reference's mask) where that passes the
        fit-quality test. Call it on the steps a chunk is computed; returns the new fixes."""
        cfg, found = self.config, {}
        for camera in [c for c in cfg.blur_cameras or () if c not in (cfg.cameras or ())]:
            fix = fixes.get(camera, CameraFix())
            image = self.restore(task, camera, np.asarray(images[camera]), fix)
            error = self.alignment_error(task, camera, image)
            if camera not in seen:
                seen[camera] = error
                continue
            if error <= cfg.knock_ratio * max(seen[camera], 1.0):
                continue
            homography = self.align(task, camera, image)
            if homography is None:
                continue
            back = self._unknock(task, camera, image, homography)
            if self.gain(task, camera, back, image) >= cfg.min_gain:
                if fix.homography is not None:  # knocked again: the new map follows the old one
                    homography = fix.homography @ homography
                found[camera] = dataclasses.replace(fix, homography=homography)
                seen[camera] = self.alignment_error(task, camera, back)
        return found

    def alignment_error(self, task: str, camera: str, image: np.ndarray) -> float:
        """The median absolute grey-level difference to the reference over its mask: robust to the arm,
        which covers a minority of a fixed camera's view, not to a moved camera."""
        ref_img, mask = self._reference(task, camera)
        diff = np.abs(image.astype(np.float32).mean(-1) - ref_img.astype(np.float32).mean(-1))
        return float(np.median(diff[mask]))

    def align(self, task: str, camera: str, image: np.ndarray) -> np.ndarray | None:
        """The (3, 3) homography that maps the reference's pixels to where ``image`` shows them (OpenCV's
        ECC, grey images, over the reference's mask); None where it does not converge."""
        ref_img, mask = self._reference(task, camera)
        grey = [
            cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY).astype(np.float32)
            for x in (ref_img, image)
        ]
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-6)
        try:
            _, warp = cv2.findTransformECC(
                grey[0], grey[1], np.eye(3, dtype=np.float32), cv2.MOTION_HOMOGRAPHY, criteria,
                mask.astype(np.uint8), 5,
            )  # fmt: skip
        except cv2.error:
            return None
        return warp.astype(np.float64)

    def _unknock(self, task: str, camera: str, image: np.ndarray, homography: np.ndarray) -> np.ndarray:
        """``image`` mapped back into the reference's frame through ``homography``, pixels it does not
        cover: ``fill``."""
        size = (image.shape[1], image.shape[0])
        flags = cv2.INTER_LINEAR + cv2.WARP_INVERSE_MAP
        back = cv2.warpPerspective(
            np.ascontiguousarray(image), homography.astype(np.float32), size, flags=flags
        )
        inside = cv2.warpPerspective(np.ones(image.shape[:2], np.uint8), homography.astype(np.float32), size,
                                     flags=flags + cv2.INTER_NEAREST - cv2.INTER_LINEAR)  # fmt: skip
        return np.where(inside[..., None] > 0, back, self._fill(task, camera))

    def rectify(
        self, task: str, images: Mapping[str, np.ndarray], fixes: Mapping[str, CameraFix]
    ) -> RectifiedImages:
        """``images`` with each camera in ``fixes`` restored (:meth:`restore`), computed on first access
        (images render lazily; so does this)."""
        for camera in fixes:
            self._reference(task, camera)
        return RectifiedImages(self, task, images, fixes)

    def observe(
        self, obs: dict[str, Any], episode: ViewEpisode, chunk_step: bool
    ) -> tuple[dict[str, Any], ViewStep]:
        """``obs`` as the policy should see it, and what was done (:class:`ViewStep`): at the episode's
        first observation the cameras are calibrated, at a chunk step (``chunk_step``: the policy computes a
        new chunk now) a blur that began since (``onset_ratio``) and a fixed camera knocked since
        (``knock_ratio``) are looked for, and the images of every camera with a fix are restored.
        ``episode`` carries what was found (updated in place)."""
        cfg, task, step = self.config, obs["task"], ViewStep()
        started = time.perf_counter()
        if episode.fixes is None:
            notes: dict[str, list[str]] = {}
            episode.fixes = self.calibrate(task, obs["images"], notes)
            step.found = {c: fix.describe() for c, fix in episode.fixes.items()}
            step.abstained = notes or None
        found: dict[str, CameraFix] = {}
        if chunk_step and cfg.onset_ratio:  # a blur that began since
            found.update(self.onset(obs["images"], episode.fixes, episode.sharp))
        if chunk_step and cfg.knock_ratio:  # a fixed camera knocked since
            found.update(self.knock(task, obs["images"], {**episode.fixes, **found}, episode.aligned))
        if found:
            episode.fixes = {**episode.fixes, **found}
            step.found = {c: fix.describe() for c, fix in found.items()}
        if step.found is not None:  # looked (the first step) or found something now: timed like a policy call
            step.ms = 1000 * (time.perf_counter() - started)
        if not episode.fixes:
            return obs, step
        step.rectified = True
        return {**obs, "images": self.rectify(task, obs["images"], episode.fixes)}, step

    def restore(self, task: str, camera: str, image: np.ndarray, fix: CameraFix) -> np.ndarray:
        """One camera's (S, S, 3) uint8 image with ``fix`` undone: its light, its noise, its blur (unless it
        holds the detail of a sharp image), then its turn (uncovered pixels: ``fill``)."""
        if fix.light is not None:
            image = fix.light.undo(image)
        if fix.noise is not None:
            image = denoise(image, fix.noise, self.config.denoise_strength)
        if fix.blur is not None and detail(image) < fix.sharp_detail:
            image = wiener_deconvolve(image, fix.blur, fix.nsr)
        if fix.angles is not None:
            image = self._turn(task, camera, image, fix.angles)
        return image if fix.homography is None else self._unknock(task, camera, image, fix.homography)

    def _turn(self, task: str, camera: str, image: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """``image`` warped back through the rotation ``angles`` (3,) rad, uncovered pixels: ``fill``."""
        warped, inside = warp_rotation(
            _chw(image), torch.as_tensor(angles, dtype=torch.float32), self.fovy[camera]
        )
        fixed = warped.round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
        return np.where(inside.numpy()[..., None], fixed, self._fill(task, camera))

    def _fill(self, task: str, camera: str) -> np.ndarray:
        """The (S, S, 3) uint8 image whose pixels stand in for those a warped view did not see."""
        ref_img, _ = self._reference(task, camera)
        return ref_img if self.config.fill == "reference" else np.zeros_like(ref_img)

    # ---------------------------------------------------------------------------------- persistence
    def save_pretrained(self, folder: str | Path) -> None:
        tensors = {}
        for task in self.tasks:
            for camera in self.config.watched:
                tensors[f"{task}/{camera}/reference"] = torch.from_numpy(self.references[task][camera])
                tensors[f"{task}/{camera}/mask"] = torch.from_numpy(self.masks[task][camera].astype(np.uint8))
        meta = {
            "schema": SCHEMA,
            "config": config_to_dict(self.config),
            "fovy": self.fovy,
            "tasks": self.tasks,
        }
        save_artifact(folder, "view", tensors, meta)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> ViewRectifier:
        tensors, meta = load_artifact(folder, "view", "view rectifier")
        if meta.get("schema") != SCHEMA:
            raise ValueError(f"{Path(folder) / 'view.json'}: schema {meta.get('schema')!r} is not {SCHEMA!r}")
        # a rectifier saved before blurs were undone names no blur cameras: it deblurs none
        saved = dict(meta["config"])
        if "wiener_nsr" in saved:  # saved with one ratio: it is the only one tried
            saved["wiener_nsrs"] = [saved.pop("wiener_nsr")]
        config = config_from_dict(ViewConfig, {"blur_cameras": [], **saved})
        try:
            refs = {
                t: {c: tensors[f"{t}/{c}/reference"].numpy() for c in config.watched} for t in meta["tasks"]
            }
            masks = {t: {c: tensors[f"{t}/{c}/mask"].numpy() for c in config.watched} for t in meta["tasks"]}
        except KeyError as err:
            raise ValueError(f"{Path(folder) / 'view.safetensors'} lacks {err}") from err
        return cls(config, refs, masks, meta["fovy"])


class RectifiedImages(Mapping):
    """``{camera: (S, S, 3) uint8}``: the fixed cameras' images restored on first access, the others
    passed through."""

    def __init__(self, rectifier: ViewRectifier, task: str, images: Mapping[str, np.ndarray], fixes):
        self._rectifier, self._task, self._images, self._fixes = rectifier, task, images, dict(fixes)
        self._done: dict[str, np.ndarray] = {}

    def __getitem__(self, camera: str) -> np.ndarray:
        if camera not in self._fixes:
            return self._images[camera]
        if camera not in self._done:
            image = np.asarray(self._images[camera])
            self._done[camera] = self._rectifier.restore(self._task, camera, image, self._fixes[camera])
        return self._done[camera]

    def __contains__(self, camera: object) -> bool:
        return camera in self._images

    def __iter__(self):
        return iter(self._images)

    def __len__(self) -> int:
        return len(self._images)


def fit_view(policy: SitePolicy, tasks: Sequence[str], config: ViewConfig | None = None) -> ViewRectifier:
    """References from the nominal first images of ``policy``'s observation of each task (seeds
    ``config.fit_seed`` + 0 .. fit_episodes - 1), with the field of view of each camera to turn back from
    the simulator (Meta-World's and LIBERO's report it; deblurring alone, ``cameras=()``, needs none).
    Unset camera lists become the policy's cameras: all of them to deblur, those mounted on a moving body
    (the wrist cameras, whose knocked mount a rotation undoes) to turn back; a simulator that cannot tell
    which those are gets none."""
    from vlashield.rollout.episode import observed_env

    config = config or ViewConfig()
    seen = tuple(policy.observation.cameras)
    if config.blur_cameras is None:
        config = dataclasses.replace(config, blur_cameras=seen)
    references: dict[str, dict[str, np.ndarray]] = {}
    masks: dict[str, dict[str, np.ndarray]] = {}
    fovy: dict[str, float] = {}
    for task in tasks:
        env = observed_env(task, policy)
        if config.cameras is None:
            mounted = getattr(env, "camera_mounted", lambda camera: False)
            config = dataclasses.replace(config, cameras=tuple(c for c in seen if mounted(c)))
        config.validate()
        if config.cameras and not hasattr(env, "camera_fovy"):
            raise ValueError(
                f"{task}: turning cameras back needs a simulator that reports camera fields of view "
                "(deblurring alone does not: cameras=())"
            )
        missing = [c for c in config.watched if c not in env.config.cameras]
        if missing:
            raise ValueError(
                f"{task}: the policy sees no camera {missing} (it sees {list(env.config.cameras)})"
            )
        fovy.update({c: env.camera_fovy(c) for c in config.cameras or ()})
        frames = []
        for seed in range(config.fit_seed, config.fit_seed + config.fit_episodes):
            obs, _ = env.reset(seed)
            frames.append({c: np.asarray(obs["images"][c]) for c in config.watched})
        env.close()
        references[task], masks[task] = {}, {}
        for camera in config.watched:
            stack = np.stack([f[camera] for f in frames]).astype(np.float32)
            references[task][camera] = np.median(stack, 0).round().astype(np.uint8)
            masks[task][camera] = stack.std(0).max(-1) < config.mask_std
    return ViewRectifier(config, references, masks, fovy)


def fit_summary(rectifier: ViewRectifier) -> dict[str, Any]:
    """Per task and camera the share of reference pixels kept by the mask."""
    return {
        t: {c: float(rectifier.masks[t][c].mean()) for c in rectifier.config.watched} for t in rectifier.tasks
    }
