"""The rectifier's parts on images with a known corruption: light, noise and point-spread function are
estimated within a stated error and undone; what no model explains passes untouched; no correction ever
leaves an image further from the nominal view than it found it."""

import numpy as np
import pytest

from vlashield.envs import corruptions as C
from vlashield.rectification.deblur import estimate_blur
from vlashield.rectification.photometric import Light, denoise, fit_light, noise_level
from vlashield.rectification.view import ViewConfig, ViewRectifier

from .helpers import textured_scene


@pytest.fixture(scope="module")
def scene():
    """(96, 96, 3) uint8, detail at several scales, levels 40-215: one camera's nominal view."""
    return textured_scene(7, 4, 50)


def rectifier(scene, **config) -> ViewRectifier:
    cfg = ViewConfig(**({"cameras": (), "blur_cameras": ("cam",)} | config))
    return ViewRectifier(cfg, {"t": {"cam": scene}}, {"t": {"cam": np.ones(scene.shape[:2], bool)}}, {})


def corrupt(perturbation, image, seed=5):
    perturbation.on_reset(None, seed)
    return perturbation.image(image, np.random.default_rng(seed))


def mean_abs(a, b) -> float:
    return float(np.abs(a.astype(float) - b).mean())


@pytest.mark.parametrize("light", [Light(0.6, 10.0, 1.0), Light(0.8, 0.0, 1.6), Light(0.45, 25.0, 0.7)])
def test_a_known_light_is_fitted_and_undone(scene, light):
    observed = np.clip(np.rint(light.apply(scene)), 0, 255).astype(np.uint8)
    found = fit_light(observed, scene, np.ones((96, 96), bool))
    assert abs(found.gain - light.gain) < 0.04 and abs(found.offset - light.offset) < 3
    assert abs(found.gamma - light.gamma) / light.gamma < 0.06
    assert mean_abs(found.undo(observed), scene) < 1.5
    assert not fit_light(scene, scene, np.ones((96, 96), bool)).departs(0.02, 1.0, 0.02)  # nominal: identity


@pytest.mark.parametrize("sigma", [12.0, 25.0])
def test_a_known_noise_level_is_estimated_and_taken_out(scene, sigma):
    noisy = C.GaussianNoise(sigma).image(scene, np.random.default_rng(0))
    assert abs(noise_level(noisy) - sigma) < 0.2 * sigma
    assert noise_level(scene) < 3.0
    view = rectifier(scene)
    cleaned = denoise(noisy, noise_level(noisy), 1.0)
    assert view.mismatch("t", "cam", cleaned) < 0.6 * view.mismatch("t", "cam", noisy)


def test_the_suite_s_disk_and_streak_are_found_by_kind_size_and_direction(scene):
    mask = np.ones((96, 96), bool)
    blur, explained = estimate_blur(corrupt(C.DefocusBlur(6.0), scene), scene, mask, 16.0)
    assert blur.kind == "disk" and abs(blur.size - 6.0) <= 1.0 and explained > 0.9
    streak = C.MotionBlur(15.0)
    blur, explained = estimate_blur(corrupt(streak, scene, seed=2), scene, mask, 16.0)
    off = abs(blur.degrees - streak._degrees) % 180
    assert blur.kind == "line" and abs(blur.size - 15.0) <= 2.0 and min(off, 180 - off) <= 5.0
    assert explained > 0.9


SUITE = [
    C.DefocusBlur(6.0),
    C.MotionBlur(15.0),
    C.GaussianNoise(20.0),
    C.ShotNoise(60.0),
    C.Brightness(0.5),
    C.Contrast(0.5),
    C.Gamma(1.0),
    C.DimLight(0.4),
    C.Occluder(0.2),
    C.Smear(0.25),
    C.Jpeg(90.0),
]


@pytest.mark.parametrize("corruption", SUITE, ids=lambda c: c.family)
def test_no_correction_leaves_an_image_further_from_the_nominal_view(scene, corruption):
    view = rectifier(scene)
    observed = corrupt(corruption, scene)
    notes: dict = {}
    fixes = view.calibrate("t", {"cam": observed}, notes)
    restored = view.rectify("t", {"cam": observed}, fixes)["cam"]
    assert view.mismatch("t", "cam", restored) <= view.mismatch("t", "cam", observed)
    if fixes:  # what it kept earned its place, and says so
        assert all(gain >= view.config.min_gain for _, gain in fixes["cam"].gains)
        assert view.mismatch("t", "cam", restored) <= (1 - view.config.min_gain) * view.mismatch(
            "t", "cam", observed
        )


def test_light_and_noise_together_are_both_undone_and_the_trace_says_what(scene):
    view = rectifier(scene)
    observed = C.GaussianNoise(15.0).image(C.DimLight(0.4).image(scene, None), np.random.default_rng(1))
    fixes = view.calibrate("t", {"cam": observed})
    fix = fixes["cam"]
    assert fix.noise is not None and abs(fix.noise - 15.0) < 3.0 and fix.light is not None
    restored = view.rectify("t", {"cam": observed}, fixes)["cam"]
    assert view.mismatch("t", "cam", restored) < 0.35 * view.mismatch(
        "t", "cam", observed
    )  # noise x 2.8 lifted
    assert set(fix.describe()) == {"noise", "light", "gains"} and [k for k, _ in fix.gains] == [
        "noise",
        "light",
    ]


def test_what_no_model_explains_passes_untouched_and_a_nominal_image_is_left_alone(scene):
    view = rectifier(scene)
    assert view.calibrate("t", {"cam": scene}) == {}
    occluded = corrupt(C.Occluder(0.3), scene)
    notes: dict = {}
    assert view.calibrate("t", {"cam": occluded}, notes) == {}
    assert view.rectify("t", {"cam": occluded}, {})["cam"] is occluded
    # a model that fits but does not restore enough is left out, with the reason
    strict = rectifier(
        scene, min_gain=0.9, min_noise=1000.0
    )  # no denoising: undoing the light lifts the noise
    dim_noisy = C.GaussianNoise(15.0).image(C.Brightness(0.6).image(scene, None), np.random.default_rng(1))
    notes = {}
    assert strict.calibrate("t", {"cam": dim_noisy}, notes) == {}
    assert notes["cam"][0].startswith("light: gain 0.4") and "(< 0.9)" in notes["cam"][0]
    with pytest.raises(ValueError, match="min_gain"):
        ViewConfig(cameras=("cam",), min_gain=1.0).validate()
    with pytest.raises(ValueError, match="blur_kinds"):
        ViewConfig(cameras=("cam",), blur_kinds=("box",)).validate()


def test_a_fixed_camera_knocked_mid_episode_is_found_and_mapped_back(scene):
    """At the first chunk the alignment error is noted; a later image whose error jumps past
    ``knock_ratio`` times it is re-aligned by a homography (ECC), kept where it passes the test."""
    import cv2

    view = rectifier(scene, knock_ratio=2.0)
    seen: dict = {}
    assert view.knock("t", {"cam": scene}, {}, seen) == {} and "cam" in seen
    assert view.knock("t", {"cam": scene}, {}, seen) == {}  # nothing moved
    turn = cv2.getRotationMatrix2D((48, 48), 4.0, 1.0)
    turn[:, 2] += (3.0, -2.0)  # turned by 4 degrees and moved by (3, -2) px
    knocked = cv2.warpAffine(scene, turn, (96, 96), borderMode=cv2.BORDER_REFLECT)
    found = view.knock("t", {"cam": knocked}, {}, seen)
    assert set(found) == {"cam"} and found["cam"].homography is not None
    restored = view.rectify("t", {"cam": knocked}, found)["cam"]
    assert view.mismatch("t", "cam", restored) < 0.1 * view.mismatch("t", "cam", knocked)
    assert "knock" in found["cam"].describe()
    with pytest.raises(ValueError, match="knock_ratio"):
        ViewConfig(cameras=("cam",), knock_ratio=0.5).validate()
