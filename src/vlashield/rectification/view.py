"""View rectification: undo what happened to a camera's images (light, noise, blur, a turn, a knock),
estimated against the camera's nominal view, and only where a model explains it.

The episode's first image (taken at the task's standard initial pose) is compared with the camera's
**reference** (:mod:`~vlashield.rectification.references`: the median nominal first image over fitting
seeds, masked to the pixels that do not move with the layout). :meth:`ViewRectifier.calibrate` runs the
fits of :mod:`~vlashield.rectification.fits` on each watched camera, in order:

1. **light and noise** (:mod:`~vlashield.rectification.photometric`), on ``blur_cameras`` (every camera the
   policy sees, by default): the gain, offset and gamma that map the reference onto the image, where they
   depart from the nominal by more than ``light_departs``, and noise above the reference's by more than
   ``min_noise`` grey levels (non-local means); the combination closest to the reference;
2. **blur** (:mod:`~vlashield.rectification.deblur`), on ``blur_cameras``: looked for only where the image
   holds less detail than the reference blurred by ``min_sigma``; the Gaussian, disk or line point-spread
   function that best explains the mismatch, Wiener-deconvolved in every later image that holds less detail
   than halfway between the reference and its blurred version (a blur that comes and goes leaves the sharp
   images alone);
3. **a turn** (:mod:`~vlashield.rectification.turn`), on ``cameras`` (those mounted on a moving body, by
   default): the rotation of a knocked wrist mount, above ``min_degrees``, warped back in every image.

**Every correction must earn its place**: each fit proposes a fix or abstains, and a proposal is kept only
when it removes at least ``min_gain`` of the image's masked mean squared error to the reference (the
fit-quality test, applied once by :func:`~vlashield.rectification.fits.fit_camera`; chosen on probe seeds,
benchmarks/rectifier_probes.py). What fails the test, or what no model describes (an occluder, a smear,
JPEG blocks), passes untouched, and ``calibrate``'s ``notes`` say why.

Later in the episode, at the steps a chunk is computed: a blur that begins (``onset_ratio`` > 0; off by
default): an image keeping less than ``onset_ratio`` of the detail of its last sharp one, its Gaussian
sigma matched on ring power spectra against that image (:meth:`ViewRectifier.onset`); and a fixed camera
knocked (``knock_ratio`` > 0; off by default): an image further from the reference than ``knock_ratio``
times it was at the first chunk, re-aligned by a homography that passes the fit-quality test
(:meth:`ViewRectifier.knock`).

What it cannot do: a camera that also moved (the benchmark's corner camera orbits the workspace under
``camera_shift``) shows parallax that no homography undoes (docs/rectification.md has the measurement), and
images that do not look like the reference at reset (another initial pose) give no reliable estimate; the
tests keep such cameras as they are. A strong blur gives back the coarse layout, not the detail.

Saved as ``DIR/view.json`` (config, per turned camera the field of view) and ``DIR/view.safetensors`` (the
references).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.policies.base import SitePolicy
from vlashield.rectification.configuration_rectification import ViewConfig
from vlashield.rectification.deblur import (
    Blur,
    detail,
    estimate_blur,
    halfway_detail,
    spectral_sigma,
    wiener_deconvolve,
)
from vlashield.rectification.fits import CameraFix, fit_camera
from vlashield.rectification.photometric import denoise
from vlashield.rectification.references import References
from vlashield.rectification.turn import estimate_turn, turn_back

__all__ = [
    "CameraFix",
    "RectifiedImages",
    "ViewConfig",
    "ViewEpisode",
    "ViewRectifier",
    "ViewStep",
    "fit_summary",
    "fit_view",
]

SCHEMA = "vlashield.view"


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
        self.config = config
        self.refs = References(references, masks, {c: fovy[c] for c in config.cameras}, config.watched)

    @property
    def tasks(self) -> list[str]:
        return self.refs.tasks

    @property
    def references(self) -> dict[str, dict[str, np.ndarray]]:
        return self.refs.images

    @property
    def masks(self) -> dict[str, dict[str, np.ndarray]]:
        return self.refs.masks

    @property
    def fovy(self) -> dict[str, float]:
        return self.refs.fovy

    def estimate(self, task: str, camera: str, image: np.ndarray) -> tuple[np.ndarray, float]:
        """The turn that brings ``image`` back onto this camera's reference (:func:`estimate_turn`)."""
        return estimate_turn(self.refs, self.config, task, camera, image)

    def estimate_blur(self, task: str, camera: str, image: np.ndarray) -> tuple[Blur | None, float]:
        """The point-spread function that blurs this camera's reference into ``image`` ((S, S, 3) uint8)
        and the share of the mismatch it explains (:func:`estimate_blur`)."""
        ref_img, ref_mask = self.refs.get(task, camera)
        cfg = self.config
        return estimate_blur(np.asarray(image), ref_img, ref_mask, cfg.max_sigma, cfg.blur_kinds)

    def sharp_detail(self, task: str, camera: str, blur: Blur) -> float:
        """:func:`halfway_detail` of this camera's reference: images with more are taken as sharp."""
        return halfway_detail(self.refs.get(task, camera)[0], blur)

    def mismatch(self, task: str, camera: str, image: np.ndarray) -> float:
        """:meth:`References.mismatch`: what the fit-quality test compares."""
        return self.refs.mismatch(task, camera, image)

    def calibrate(
        self, task: str, images: Mapping[str, np.ndarray], notes: dict[str, list[str]] | None = None
    ) -> dict[str, CameraFix]:
        """``{camera: CameraFix}`` for the watched cameras whose light, noise, blur or turn a model explains
        and whose correction passes the fit-quality test (:func:`fit_camera`). ``notes`` (camera ->
        reasons), where given, receives why a correction that was considered was left out."""
        fixes = {}
        for camera in self.config.watched:
            said: list[str] = []
            fix = fit_camera(self.refs, self.config, task, camera, np.asarray(images[camera]), said)
            if fix is not None:
                fixes[camera] = fix
            if said and notes is not None:
                notes[camera] = said
        return fixes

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
        that alignment error, :meth:`References.alignment_error`, filled in place; starts empty each episode),
        re-aligned by a homography (OpenCV's ECC over the reference's mask) where that passes the
        fit-quality test. Call it on the steps a chunk is computed; returns the new fixes."""
        cfg, found = self.config, {}
        for camera in [c for c in cfg.blur_cameras or () if c not in (cfg.cameras or ())]:
            fix = fixes.get(camera, CameraFix())
            image = self.restore(task, camera, np.asarray(images[camera]), fix)
            error = self.refs.alignment_error(task, camera, image)
            if camera not in seen:
                seen[camera] = error
                continue
            if error <= cfg.knock_ratio * max(seen[camera], 1.0):
                continue
            homography = self.align(task, camera, image)
            if homography is None:
                continue
            back = self._unknock(task, camera, image, homography)
            if self.refs.gain(task, camera, back, image) >= cfg.min_gain:
                if fix.homography is not None:  # knocked again: the new map follows the old one
                    homography = fix.homography @ homography
                found[camera] = dataclasses.replace(fix, homography=homography)
                seen[camera] = self.refs.alignment_error(task, camera, back)
        return found

    def align(self, task: str, camera: str, image: np.ndarray) -> np.ndarray | None:
        """The (3, 3) homography that maps the reference's pixels to where ``image`` shows them (OpenCV's
        ECC, grey images, over the reference's mask); None where it does not converge."""
        ref_img, mask = self.refs.get(task, camera)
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
        return np.where(inside[..., None] > 0, back, self.refs.fill(task, camera, self.config.fill))

    def rectify(
        self, task: str, images: Mapping[str, np.ndarray], fixes: Mapping[str, CameraFix]
    ) -> RectifiedImages:
        """``images`` with each camera in ``fixes`` restored (:meth:`restore`), computed on first access
        (images render lazily; so does this)."""
        for camera in fixes:
            self.refs.get(task, camera)  # an unknown task fails here, not at first access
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
            image = turn_back(self.refs, task, camera, image, fix.angles, self.config.fill)
        return image if fix.homography is None else self._unknock(task, camera, image, fix.homography)

    # ---------------------------------------------------------------------------------- persistence
    def save_pretrained(self, folder: str | Path) -> None:
        meta = {"schema": SCHEMA, "config": config_to_dict(self.config), "fovy": self.fovy,
                "tasks": self.tasks}  # fmt: skip
        save_artifact(folder, "view", self.refs.tensors(), meta)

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
        source = str(Path(folder) / "view.safetensors")
        refs = References.from_tensors(tensors, meta["tasks"], config.watched, meta["fovy"], source)
        return cls(config, refs.images, refs.masks, meta["fovy"])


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
