"""View rectification: undo a blur and a rotation of a camera, estimated from the episode's first image.

A camera whose pose change is a pure rotation R (a knocked wrist mount; a fixed camera panned or tilted
in place) sees the scene through the homography K R K^-1, which a warp undoes exactly up to the pixels the
turned view no longer covers. The episode's first image (taken at the task's standard initial pose) is
aligned with a **reference**: the per-pixel median of nominal first images over fitting seeds, masked to
the pixels whose spread across those layouts stays under ``mask_std`` grey levels (what moves with the
layout, e.g. the object, is left out). The rotation (angles about the camera's x, y and z axes, radians)
minimises the masked squared photometric error: a coarse grid over the three angles at Gaussian blur
sigma 4 px, then Adam from the ``refine`` best grid points at sigma 4, 2 and 1 px, on images
area-downsampled to at most ``work_size`` px (96: the benchmark's own size; LIBERO's 256 px renders
cost 1.7-2.8 s per estimate at full size). When the largest
angle exceeds ``min_degrees`` the camera is taken as turned, and every image of the episode from that
camera is warped back through R; pixels the turned view did not see are filled from the reference.

A **blur** (cameras ``blur_cameras``) is found the same way: the Gaussian sigma whose blur of the
reference best matches the first image over the mask's interior (:mod:`vlashield.rectification.deblur`). Above
``min_sigma`` the camera is taken as blurred, and every later image of it that holds less detail than
halfway (geometrically) between the reference and its blurred version is Wiener-deconvolved before any
turn is undone; so a blur that comes and goes (the intermittent variants) leaves the sharp images alone.
A blur that begins later (``onset_ratio`` > 0; off by default) is looked for at every chunk: a camera's
image that keeps less than ``onset_ratio`` of the detail of its last sharp image is taken as blurred, its
sigma matched on ring power spectra against that image (the scene moved since, a wrist camera most), and
it is deblurred from then on like a blur found at the first step (:meth:`ViewRectifier.onset`).

What it cannot do: a camera that also moved (the benchmark's corner camera orbits the workspace under
``camera_shift``) shows parallax that no homography undoes (docs/correction.md has the measurement), and
images that do not look like the reference at reset (another initial pose) give no reliable estimate;
the thresholds keep such cameras as they are. A blur gives back the coarse layout, not the detail.

Saved as ``DIR/view.json`` (config, per turned camera the field of view) and ``DIR/view.safetensors``
(``<task>/<camera>/reference`` (H, W, 3) uint8 and ``.../mask`` (H, W) uint8, for every watched camera).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from vlashield import seeds
from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.policies.base import SitePolicy
from vlashield.rectification.deblur import (
    detail,
    estimate_sigma,
    gaussian_blur,
    halfway_detail,
    spectral_sigma,
    wiener_deblur,
)

__all__ = [
    "CameraFix",
    "RectifiedImages",
    "ViewConfig",
    "ViewRectifier",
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
    min_degrees: float = 3.0  # a camera turned by less is left as it is
    grid_degrees: float = 20.0  # the coarse grid spans +- this about each axis (5 points per axis)
    refine: int = 2  # grid points refined by Adam
    iterations: int = 50  # Adam steps per blur level
    work_size: int = 96  # px: a turn is estimated on images area-downsampled to at most this size
    blur_cameras: tuple[str, ...] | None = None  # the cameras whose blur is undone; None: all the policy's
    min_sigma: float = 2.0  # px: a camera blurred by less is left as it is
    max_sigma: float = 16.0  # px: the largest blur looked for (in steps of 0.5)
    wiener_nsr: float = 1e-3  # the Wiener filter's noise-to-signal ratio (chosen on probe seeds: docs)
    # a blur that begins after the first step: looked for where a chunk's image keeps less than this share
    # of its camera's last sharp detail (0: off; what nominal and blurred images keep: docs/correction.md)
    onset_ratio: float = 0.0

    @property
    def watched(self) -> tuple[str, ...]:
        """Every camera with a reference: the turned and the blurred ones."""
        return tuple(dict.fromkeys((*(self.cameras or ()), *(self.blur_cameras or ()))))

    def validate(self) -> None:
        if not self.watched:
            raise ValueError("ViewConfig.cameras and blur_cameras name no camera")
        if self.fit_episodes < 2 or self.refine < 1 or self.iterations < 1 or self.work_size < 16:
            raise ValueError("fit_episodes must be >= 2, refine and iterations >= 1, work_size >= 16 px")
        if self.min_degrees < 0 or self.mask_std <= 0 or self.grid_degrees <= 0:
            raise ValueError("min_degrees must be >= 0, mask_std and grid_degrees > 0")
        if not 0 <= self.min_sigma < self.max_sigma or self.wiener_nsr <= 0:
            raise ValueError("need 0 <= min_sigma < max_sigma and wiener_nsr > 0")
        if not 0 <= self.onset_ratio < 1:
            raise ValueError(f"onset_ratio must be in [0, 1), got {self.onset_ratio}")


@dataclass(frozen=True)
class CameraFix:
    """What to undo in one camera's images this episode."""

    angles: np.ndarray | None = None  # (3,) rad: the turn back (None: not turned)
    sigma: float | None = None  # px: the blur (None: not blurred)
    sharp_detail: float = 0.0  # an image with more detail (:func:`detail`) than this is taken as sharp

    def describe(self) -> dict[str, Any]:
        """For the trace: the turn in degrees and the blur's sigma, where found."""
        out: dict[str, Any] = {}
        if self.angles is not None:
            out["degrees"] = np.degrees(self.angles).round(2).tolist()
        if self.sigma is not None:
            out["sigma"] = self.sigma
        return out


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
    """(C, S, S) blurred by :func:`gaussian_blur` (the blur estimator's own)."""
    return torch.from_numpy(gaussian_blur(image.permute(1, 2, 0).numpy(), sigma)).permute(2, 0, 1)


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

    def estimate_blur(self, task: str, camera: str, image: np.ndarray) -> float:
        """The Gaussian sigma (px) that blurs this camera's reference into ``image`` ((S, S, 3) uint8)."""
        ref_img, ref_mask = self._reference(task, camera)
        return estimate_sigma(np.asarray(image), ref_img, ref_mask, self.config.max_sigma)

    def sharp_detail(self, task: str, camera: str, sigma: float) -> float:
        """:func:`halfway_detail` of this camera's reference: images with more are taken as sharp."""
        ref_img, _ = self._reference(task, camera)
        return halfway_detail(ref_img, sigma)

    def calibrate(self, task: str, images: Mapping[str, np.ndarray]) -> dict[str, CameraFix]:
        """``{camera: CameraFix}`` for the watched cameras blurred by more than ``min_sigma`` or turned by
        more than ``min_degrees`` (the turn estimated on the deblurred image)."""
        cfg, fixes = self.config, {}
        for camera in cfg.watched:
            image, sigma, sharp_detail = np.asarray(images[camera]), None, 0.0
            # a sharp image that does not line up (a turned camera) matches a blurred reference best, so
            # only an image with less detail than the reference blurred by min_sigma is looked at for a blur
            if camera in (cfg.blur_cameras or ()) and detail(image) < self.sharp_detail(
                task, camera, cfg.min_sigma
            ):
                found = self.estimate_blur(task, camera, image)
                if found > cfg.min_sigma:
                    sigma, sharp_detail = found, self.sharp_detail(task, camera, found)
                    image = wiener_deblur(image, sigma, cfg.wiener_nsr)
            angles = None
            if camera in (cfg.cameras or ()):
                estimate, _ = self.estimate(task, camera, image)
                angles = estimate if np.degrees(np.abs(estimate).max()) > cfg.min_degrees else None
            if sigma is not None or angles is not None:
                fixes[camera] = CameraFix(angles, sigma, sharp_detail)
        return fixes

    def onset(
        self, images: Mapping[str, np.ndarray], fixes: Mapping[str, CameraFix], sharp: dict[str, tuple]
    ) -> dict[str, CameraFix]:
        """The blur cameras without a blur in ``fixes`` whose image holds less than ``onset_ratio`` of the
        detail of their last sharp image (``sharp``: camera -> (image, detail), updated in place with every
        image that is not such a drop), with their blur estimated against that image
        (:func:`spectral_sigma`): a blur that began after the first step. Call it on the steps a chunk is
        computed; ``sharp`` starts empty each episode."""
        cfg, found = self.config, {}
        for camera in cfg.blur_cameras or ():
            old = fixes.get(camera)
            if old is not None and old.sigma is not None:
                continue
            image = np.asarray(images[camera])
            now, last = detail(image), sharp.get(camera)
            if last is not None and now < cfg.onset_ratio * last[1]:
                sigma = spectral_sigma(image, last[0], cfg.max_sigma)
                if sigma > cfg.min_sigma:
                    angles = None if old is None else old.angles
                    found[camera] = CameraFix(angles, sigma, halfway_detail(last[0], sigma))
                    continue
            sharp[camera] = (image, now)
        return found

    def rectify(
        self, task: str, images: Mapping[str, np.ndarray], fixes: Mapping[str, CameraFix]
    ) -> RectifiedImages:
        """``images`` with each camera in ``fixes`` restored (:meth:`restore`), computed on first access
        (images render lazily; so does this)."""
        for camera in fixes:
            self._reference(task, camera)
        return RectifiedImages(self, task, images, fixes)

    def restore(self, task: str, camera: str, image: np.ndarray, fix: CameraFix) -> np.ndarray:
        """One camera's (S, S, 3) uint8 image deblurred (unless it holds the detail of a sharp one), then
        warped back (uncovered pixels from the reference)."""
        if fix.sigma is not None and detail(image) < fix.sharp_detail:
            image = wiener_deblur(image, fix.sigma, self.config.wiener_nsr)
        if fix.angles is None:
            return image
        ref_img, _ = self._reference(task, camera)
        warped, inside = warp_rotation(
            _chw(image),
            torch.as_tensor(fix.angles, dtype=torch.float32),
            self.fovy[camera],
        )
        fixed = warped.round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
        return np.where(inside.numpy()[..., None], fixed, ref_img)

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
        config = config_from_dict(ViewConfig, {"blur_cameras": [], **meta["config"]})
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
