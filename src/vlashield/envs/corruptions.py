"""The corruption suite: what a real camera does that the benchmark's own blur and camera shift do not.

Closed-loop evaluation only (never in collection mixes): a remedy built against Table 1's Gaussian blur and
orbit is judged here on corruptions it was not built for. Modelled on ImageNet-C's families (noise, blur,
digital, weather-like lighting) and on LIBERO-Plus / LIBERO-PRO's camera and lighting axes:

===================  =====================================================  ============================
family               edits (every camera image unless said)                 strength (unit)
===================  =====================================================  ============================
``defocus_blur``     convolved with a disk (an out-of-focus lens)           disk radius (px)
``motion_blur``      convolved with a line at an angle drawn per episode    streak length (px)
``gaussian_noise``   + N(0, s^2) per pixel, new every step                  std (grey levels)
``shot_noise``       Poisson photon counts, new every step                  std at full white (grey levels)
``brightness``       x * (1 - s) (a dimmer light)                           gain lost (0-1)
``contrast``         mean + (x - mean) * (1 - s)                            contrast lost (0-1)
``gamma``            255 (x / 255) ** (1 + s) (darker mid-tones)            exponent - 1
``dim_light``        contrast then brightness at the same s                 as both (0-1)
``occluder``         a dark disc fixed on the lens, placed per episode      radius (share of image size)
``smear``            a disc fixed on the lens blurred by 8 px, per episode  radius (share of image size)
``jpeg``             JPEG-compressed at quality 100 - s (OpenCV)            quality lost (0-99)
``camera_knock``     every camera turned about its own centre and moved     turn (degrees); moves 2 mm/deg
===================  =====================================================  ============================

All draws follow :mod:`vlashield.envs.perturbations` (a pure function of seed, variant name and step), so
shielded and unshielded arms see the same corruption. A knock is a camera pose, so its schedule says when
it happens (``camera_knock/step40``: from step 40 on); image corruptions are continuous by default.
Kernels and the JPEG codec come from OpenCV (``cv2.filter2D``, ``cv2.imencode``), with
``BORDER_REFLECT`` borders.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import cv2
import mujoco
import numpy as np

from vlashield.envs.perturbation_base import EPISODE_DRAW, VISION_UPSTREAM, Perturbation

if TYPE_CHECKING:
    from vlashield.envs.metaworld_env import MetaWorldTaskEnv

__all__ = [
    "CORRUPTIONS",
    "Brightness",
    "CameraKnock",
    "Contrast",
    "DefocusBlur",
    "DimLight",
    "Gamma",
    "GaussianNoise",
    "Jpeg",
    "MotionBlur",
    "Occluder",
    "ShotNoise",
    "Smear",
    "disk_kernel",
    "line_kernel",
]

KNOCK_METRES_PER_DEGREE = 0.002  # a knock that turns a camera by 10 degrees also moves it by 2 cm


def _uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def disk_kernel(radius: float) -> np.ndarray:
    """(2R+1, 2R+1) float32 disk of ``radius`` px summing to 1, its rim anti-aliased (R = ceil(radius))."""
    reach = max(int(np.ceil(radius)), 1)
    yy, xx = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    kernel = np.clip(radius + 0.5 - np.hypot(yy, xx), 0.0, 1.0).astype(np.float32)
    return kernel / kernel.sum()


def line_kernel(length: float, degrees: float) -> np.ndarray:
    """(K, K) float32 straight streak of ``length`` px at ``degrees`` (counter-clockwise from the image's
    x axis) through the centre, summing to 1: a camera moving in a straight line while the shutter is open.
    Drawn with OpenCV's anti-aliased line on a 4x finer grid, then area-averaged."""
    size = 2 * int(np.ceil(length / 2)) + 1
    fine, scale = np.zeros((4 * size, 4 * size), np.float32), 4
    centre = (4 * size - 1) / 2
    dx, dy = (
        np.cos(np.radians(degrees)) * length / 2 * scale,
        -np.sin(np.radians(degrees)) * length / 2 * scale,
    )
    shift = 4  # cv2.line's sub-pixel bits
    ends = [(round((centre + s * dx) * 2**shift), round((centre + s * dy) * 2**shift)) for s in (-1, 1)]
    cv2.line(fine, ends[0], ends[1], 1.0, thickness=scale, lineType=cv2.LINE_AA, shift=shift)
    kernel = cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA)
    return kernel / kernel.sum()


def convolve(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """(S, S, 3) image convolved with ``kernel`` over its spatial axes (reflected borders), float32."""
    flipped = np.ascontiguousarray(kernel[::-1, ::-1])  # filter2D correlates
    return cv2.filter2D(image.astype(np.float32), -1, flipped, borderType=cv2.BORDER_REFLECT)


@dataclass
class _ImageCorruption(Perturbation):
    stage: ClassVar[str | None] = VISION_UPSTREAM


@dataclass
class DefocusBlur(_ImageCorruption):
    """Convolution with a disk of radius ``strength`` px."""

    family: ClassVar[str] = "defocus_blur"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _uint8(convolve(image, disk_kernel(self.strength)))


@dataclass
class MotionBlur(_ImageCorruption):
    """Convolution with a straight streak of ``strength`` px, its direction drawn per episode (uniform on
    0-180 degrees)."""

    family: ClassVar[str] = "motion_blur"
    _degrees: float = field(default=0.0, init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        self._degrees = float(self.rng(seed, EPISODE_DRAW).uniform(0.0, 180.0))

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _uint8(convolve(image, line_kernel(self.strength, self._degrees)))


@dataclass
class GaussianNoise(_ImageCorruption):
    """Independent N(0, ``strength``^2) grey levels on every pixel and channel, new at every step."""

    family: ClassVar[str] = "gaussian_noise"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _uint8(image + rng.normal(0.0, self.strength, size=image.shape))


@dataclass
class ShotNoise(_ImageCorruption):
    """Photon noise: a pixel of intensity x (0-1) counts Poisson(x c) photons, c = (255 / strength)^2, so
    the noise's std is ``strength`` grey levels at full white and less in the dark."""

    family: ClassVar[str] = "shot_noise"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        photons = (255.0 / self.strength) ** 2
        return _uint8(rng.poisson(image / 255.0 * photons) / photons * 255.0)


@dataclass
class Brightness(_ImageCorruption):
    """A dimmer light: every grey level scaled by 1 - ``strength`` (0 <= strength < 1)."""

    family: ClassVar[str] = "brightness"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _uint8(image * (1.0 - self.strength))


@dataclass
class Contrast(_ImageCorruption):
    """Contrast lowered by ``strength`` (0-1) about the image's mean grey level (ImageNet-C's)."""

    family: ClassVar[str] = "contrast"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean = image.mean()
        return _uint8(mean + (image - mean) * (1.0 - self.strength))


@dataclass
class Gamma(_ImageCorruption):
    """255 (x / 255) ** (1 + ``strength``): mid-tones darkened, black and white kept."""

    family: ClassVar[str] = "gamma"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _uint8(255.0 * (image / 255.0) ** (1.0 + self.strength))


@dataclass
class DimLight(_ImageCorruption):
    """A dimmer, flatter light: :class:`Contrast` then :class:`Brightness`, both at ``strength``."""

    family: ClassVar[str] = "dim_light"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean = image.mean()
        return _uint8((mean + (image - mean) * (1.0 - self.strength)) * (1.0 - self.strength))


@dataclass
class _LensDisc(_ImageCorruption):
    """A disc of radius ``strength`` x the image size at a place on the lens drawn per episode (its centre
    uniform over the middle 60% of the image), the same place in every camera."""

    _centre: tuple[float, float] = field(default=(0.5, 0.5), init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        y, x = self.rng(seed, EPISODE_DRAW).uniform(0.2, 0.8, size=2)
        self._centre = (float(y), float(x))

    def disc(self, shape: tuple[int, ...]) -> np.ndarray:
        """(H, W) float32 coverage of the disc, its rim anti-aliased over one pixel."""
        h, w = shape[:2]
        yy, xx = np.mgrid[0:h, 0:w] + 0.5
        r = np.hypot(yy - self._centre[0] * h, xx - self._centre[1] * w)
        return np.clip(self.strength * min(h, w) + 0.5 - r, 0.0, 1.0).astype(np.float32)


@dataclass
class Occluder(_LensDisc):
    """A dark disc (grey level 20) stuck on the lens."""

    family: ClassVar[str] = "occluder"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cover = self.disc(image.shape)[..., None]
        return _uint8(image * (1.0 - cover) + 20.0 * cover)


@dataclass
class Smear(_LensDisc):
    """A smudge on the lens: inside the disc the image is Gaussian-blurred by 8 px."""

    family: ClassVar[str] = "smear"
    sigma: ClassVar[float] = 8.0

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        cover = self.disc(image.shape)[..., None]
        blurred = cv2.GaussianBlur(
            image.astype(np.float32), (0, 0), self.sigma, borderType=cv2.BORDER_REFLECT
        )
        return _uint8(image * (1.0 - cover) + blurred * cover)


@dataclass
class Jpeg(_ImageCorruption):
    """JPEG compression at quality 100 - ``strength`` (OpenCV's codec; 0 <= strength <= 99)."""

    family: ClassVar[str] = "jpeg"

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        quality = round(100 - min(self.strength, 99.0))
        ok, data = cv2.imencode(
            ".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
        )
        decoded = cv2.imdecode(data, cv2.IMREAD_COLOR) if ok else None
        if decoded is None:
            raise RuntimeError("OpenCV failed to JPEG-encode or decode an image")
        return np.ascontiguousarray(decoded[..., ::-1])


@dataclass
class CameraKnock(Perturbation):
    """Every camera knocked: turned about its own optical centre by ``strength`` degrees (about an axis
    drawn per episode) and moved by ``KNOCK_METRES_PER_DEGREE`` x ``strength`` in a direction drawn per
    episode, both in the frame the camera is attached to (a wrist camera's body, the world for the others).
    Unlike ``camera_shift`` (an orbit of the fixed cameras about the workspace), nothing here is a pure
    rotation of the image once the camera has moved."""

    family: ClassVar[str] = "camera_knock"
    stage: ClassVar[str | None] = VISION_UPSTREAM
    _turn: tuple[float, ...] = field(default=(1.0, 0.0, 0.0, 0.0), init=False, repr=False)
    _move: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        rng = self.rng(seed, EPISODE_DRAW)
        axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        quat = np.empty(4)
        mujoco.mju_axisAngle2Quat(quat, axis, np.radians(self.strength))
        self._turn = tuple(float(q) for q in quat)
        dx, dy, dz = (float(m) for m in direction * KNOCK_METRES_PER_DEGREE * self.strength)
        self._move = (dx, dy, dz)

    def camera(self, env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
        model, turn = env.model, np.asarray(self._turn)
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, turn)
        for cam in env.config.cameras:
            cid = model.camera(cam).id
            if model.cam_mode[cid] == mujoco.mjtCamLight.mjCAMLIGHT_TRACK:  # a world orientation (cam_mat0)
                model.cam_mat0[cid] = (rot.reshape(3, 3) @ env.nominal_cam_mat0[cid].reshape(3, 3)).ravel()
            model.cam_pos[cid] = env.nominal_cam_pos[cid] + np.asarray(self._move)
            out = np.empty(4)
            mujoco.mju_mulQuat(out, turn, env.nominal_cam_quat[cid])
            model.cam_quat[cid] = out


CORRUPTIONS: dict[str, type[Perturbation]] = {
    cls.family: cls
    for cls in (
        DefocusBlur,
        MotionBlur,
        GaussianNoise,
        ShotNoise,
        Brightness,
        Contrast,
        Gamma,
        DimLight,
        Occluder,
        Smear,
        Jpeg,
        CameraKnock,
    )
}
