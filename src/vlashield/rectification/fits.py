"""The corrections the rectifier considers for one camera, each a fit that proposes a fix or abstains,
and the one runner that applies the fit-quality test to every proposal.

In order, on the cameras that may be restored (``blur_cameras``): light and noise (the combination, noise
first, that brings the image closest to the reference), then a blur; on the cameras that may be turned
back (``cameras``): a turn. Each fit sees the image as the fits before it left it. A fit returns a
:class:`Fit`: a :class:`Proposal` (the fix fields, the image it gives, what it is in words) or none, and the
reasons it abstained from anything it considered. :func:`fit_camera` keeps a proposal only where it
removes at least ``min_gain`` of the image's mismatch to the reference (the fit-quality test, chosen on
probe seeds: benchmarks/rectifier_probes.py), and notes why where it does not.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlashield.rectification.configuration_rectification import ViewConfig
from vlashield.rectification.deblur import Blur, detail, estimate_blur, halfway_detail, wiener_deconvolve
from vlashield.rectification.photometric import Light, denoise, fit_light, noise_level
from vlashield.rectification.references import References
from vlashield.rectification.turn import estimate_turn, turn_back

__all__ = ["CameraFix", "Fit", "Proposal", "fit_blur", "fit_camera", "fit_light_and_noise", "fit_turn"]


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
class Proposal:
    """A fix a model proposes: the :class:`CameraFix` ``fields`` it sets, the ``image`` it gives, ``what``
    it is (in words: the reason it was left out names it) and ``gains()``, the share of the mismatch each
    of its steps removes, in order (computed only for a proposal kept)."""

    fields: dict[str, Any]
    image: np.ndarray
    what: str
    gains: Callable[[], list[tuple[str, float]]]


@dataclass
class Fit:
    proposal: Proposal | None = None  # None: nothing to fix, or the model abstains
    abstained: list[str] = field(default_factory=list)  # why what was considered is left out


FitFn = Callable[[References, ViewConfig, str, str, np.ndarray], Fit]


def fit_light_and_noise(refs: References, cfg: ViewConfig, task: str, camera: str, image: np.ndarray) -> Fit:
    """Noise above the reference's by ``min_noise`` grey levels (non-local means) and a change of light
    departing from the nominal by ``light_departs`` (gain, offset, gamma): of every combination, noise
    first, the one that brings the image closest to the reference."""
    ref_img, mask = refs.get(task, camera)
    level, light = noise_level(image), fit_light(image, ref_img, mask) if cfg.light else Light()
    steps: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
    if level > refs.noise(task, camera) + cfg.min_noise:
        steps["noise"] = lambda x: denoise(x, level, cfg.denoise_strength)
    if light.departs(*cfg.light_departs):
        steps["light"] = light.undo
    if not steps:
        return Fit()
    best, restored = _closest(refs, task, camera, image, steps)
    what = {"noise": f"noise: denoising {level:.1f} grey levels", "light": f"light: {light.describe()}"}
    fit = Fit(abstained=[f"{what[k]} is not part of the closest restoration" for k in steps if k not in best])
    if not best:
        return fit

    def gains() -> list[tuple[str, float]]:  # each correction's gain against the image before it
        out, before = [], image
        for kind in best:
            after = steps[kind](before)
            out.append((kind, refs.gain(task, camera, after, before)))
            before = after
        return out

    found = {"noise": level if "noise" in best else None, "light": light if "light" in best else None}
    fit.proposal = Proposal(found, restored, " + ".join(what[k] for k in best), gains)
    return fit


def _closest(
    refs: References, task: str, camera: str, image: np.ndarray, steps: dict[str, Callable]
) -> tuple[tuple[str, ...], np.ndarray]:
    """Of every subset of ``steps`` (name -> image function, applied in their order), the one whose
    result is closest to the reference, and that result (the empty subset: ``image`` itself)."""
    names = list(steps)
    best: tuple[tuple[str, ...], np.ndarray, float] = ((), image, refs.mismatch(task, camera, image))
    for subset in range(1, 2 ** len(names)):
        chosen = tuple(n for i, n in enumerate(names) if subset >> i & 1)
        out = image
        for name in chosen:
            out = steps[name](out)
        error = refs.mismatch(task, camera, out)
        if error < best[2]:
            best = (chosen, out, error)
    return best[0], best[1]


def fit_blur(refs: References, cfg: ViewConfig, task: str, camera: str, image: np.ndarray) -> Fit:
    """A blur, looked for where the image holds less detail than the reference blurred by ``min_sigma``:
    the point-spread function of ``blur_kinds`` that best explains the mismatch (at least
    ``min_explained`` of it, spreading more than ``min_sigma`` px), Wiener-deconvolved with the ratio of
    ``wiener_nsrs`` (none below the image's own) that restores it best."""
    ref_img, ref_mask = refs.get(task, camera)
    if detail(image) >= halfway_detail(ref_img, Blur("gaussian", max(cfg.min_sigma, 0.5))):
        return Fit()
    blur, explained = estimate_blur(np.asarray(image), ref_img, ref_mask, cfg.max_sigma, cfg.blur_kinds)
    if blur is None or blur.spread <= cfg.min_sigma:
        return Fit()
    if explained < cfg.min_explained:
        return Fit(abstained=[f"blur: {blur.describe()} explains {explained:.2f} of the mismatch"])
    floor = noise_level(image) ** 2 / max(float(image.var()), 1.0)
    tried = {n: wiener_deconvolve(image, blur, n) for n in sorted({max(n, floor) for n in cfg.wiener_nsrs})}
    nsr = max(tried, key=lambda n: refs.gain(task, camera, tried[n], image))
    found = {"blur": blur, "nsr": nsr, "sharp_detail": halfway_detail(ref_img, blur)}
    gain = [("blur", refs.gain(task, camera, tried[nsr], image))]
    return Fit(Proposal(found, tried[nsr], f"blur: {blur.describe()} (nsr {nsr:g})", lambda: gain))


def fit_turn(refs: References, cfg: ViewConfig, task: str, camera: str, image: np.ndarray) -> Fit:
    """A turn of more than ``min_degrees`` (:func:`estimate_turn`), turned back."""
    angles, _ = estimate_turn(refs, cfg, task, camera, image)
    degrees = np.degrees(angles)
    if np.abs(degrees).max() <= cfg.min_degrees:
        return Fit()
    back = turn_back(refs, task, camera, image, angles, cfg.fill)
    gain = [("turn", refs.gain(task, camera, back, image))]
    return Fit(Proposal({"angles": angles}, back, f"turn: {degrees.round(1).tolist()} deg", lambda: gain))


def fit_camera(
    refs: References, cfg: ViewConfig, task: str, camera: str, image: np.ndarray, notes: list[str]
) -> CameraFix | None:
    """One camera's :class:`CameraFix` from the fits that apply to it (module doc), None where none is
    kept; ``notes`` receives why what was considered is left out."""
    fits: list[FitFn] = [fit_light_and_noise, fit_blur] if camera in (cfg.blur_cameras or ()) else []
    fits += [fit_turn] if camera in (cfg.cameras or ()) else []
    fix: dict[str, Any] = {}
    gains: list[tuple[str, float]] = []
    for fit_fn in fits:
        fit = fit_fn(refs, cfg, task, camera, image)
        notes += fit.abstained
        proposal = fit.proposal
        if proposal is None:
            continue
        gain = refs.gain(task, camera, proposal.image, image)  # the fit-quality test
        if gain < cfg.min_gain:
            notes.append(f"{proposal.what} removes {gain:.2f} of the mismatch (< {cfg.min_gain})")
            continue
        fix |= proposal.fields
        gains += proposal.gains()
        image = proposal.image
    return CameraFix(**fix, gains=tuple(gains)) if fix else None
