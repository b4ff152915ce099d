"""The rectifier's settings (:class:`ViewConfig`), each chosen on probe seeds or left off where it was not
(docs/rectification.md, "The settings' probes")."""

from __future__ import annotations

from dataclasses import dataclass

from vlashield import seeds
from vlashield.rectification.deblur import BLUR_KINDS

__all__ = ["ViewConfig"]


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
    # (benchmarks/view_probes.py, docs/rectification.md; 1e-3 until the probe was re-run with 40 episodes per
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
    # of its camera's last sharp detail (0: off; what nominal and blurred images keep: docs/rectification.md)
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
