"""The corruption suite: each corruption does what its docstring says, deterministically from the seed,
combinations apply their parts, and none of it reaches the collection mixes."""

import numpy as np
import pytest

from vlashield.envs import corruptions as C
from vlashield.envs.perturbations import (
    CORRUPTION_VARIANTS,
    TABLE1_VARIANTS,
    Combined,
    PerturbedEnv,
    make_variant,
)

from .helpers import textured_scene


@pytest.fixture(scope="module")
def scene():
    """(96, 96, 3) uint8 with detail at several scales, levels within 40-215 (no clipping under noise)."""
    return textured_scene(3, 5, 40)


def drawn(perturbation, seed: int = 5):
    """The perturbation with its per-episode draws made for ``seed`` (no simulator needed)."""
    perturbation.on_reset(None, seed)
    return perturbation


def test_kernels_sum_to_one_and_have_their_shape():
    disk = C.disk_kernel(6.0)
    assert disk.shape == (13, 13) and abs(disk.sum() - 1) < 1e-5 and disk[6, 6] > 0 and disk[0, 0] == 0
    line, mid = C.line_kernel(21.0, 0.0), 11  # horizontal: its weight on the middle rows (one pixel wide)
    assert line.shape == (23, 23) and abs(line.sum() - 1) < 1e-5 and line[mid - 1 : mid + 2].sum() > 0.99
    steep = C.line_kernel(21.0, 90.0)
    assert steep[:, mid - 1 : mid + 2].sum() > 0.99


def test_blurs_keep_the_mean_and_take_the_detail(scene):
    for corruption in (C.DefocusBlur(8.0), drawn(C.MotionBlur(24.0))):
        out = corruption.image(scene, np.random.default_rng(0))
        assert out.dtype == np.uint8 and out.shape == scene.shape
        assert abs(out.mean() - scene.mean()) < 1.0
        assert (
            np.abs(np.diff(out.astype(float), axis=1)).mean()
            < 0.5 * np.abs(np.diff(scene.astype(float), axis=1)).mean()
        )


def test_a_motion_streak_spreads_a_dot_along_its_drawn_direction():
    dot = np.zeros((64, 64, 3), np.uint8)
    dot[32, 32] = 255
    blur = drawn(C.MotionBlur(20.0), seed=11)
    out = C.convolve(dot, C.line_kernel(20.0, blur._degrees))[..., 0]
    ys, xs = np.nonzero(out > out.max() * 0.2)
    angle = np.degrees(np.arctan2(-(ys - 32), xs - 32)) % 180  # image rows grow downwards
    spread = np.hypot(ys - 32, xs - 32).max()
    assert spread >= 8  # a streak, not a dot
    assert np.median(np.minimum(abs(angle - blur._degrees), 180 - abs(angle - blur._degrees))) < 10
    assert drawn(C.MotionBlur(20.0), seed=11)._degrees == blur._degrees  # the same seed, the same streak
    assert drawn(C.MotionBlur(20.0), seed=12)._degrees != blur._degrees


def test_noise_has_its_stated_level_and_is_new_every_step(scene):
    grey = np.full((96, 96, 3), 128, np.uint8)
    noise = C.GaussianNoise(20.0)
    a, b = noise.image(grey, np.random.default_rng(1)), noise.image(grey, np.random.default_rng(2))
    assert abs((a.astype(float) - 128).std() - 20.0) < 1.0 and not np.array_equal(a, b)
    shot = C.ShotNoise(40.0)
    white, dark = np.full((96, 96, 3), 255, np.uint8), np.full((96, 96, 3), 40, np.uint8)
    lo = (shot.image(dark, np.random.default_rng(0)).astype(float) - 40).std()
    hi = (shot.image(white * 0 + 200, np.random.default_rng(0)).astype(float) - 200).std()
    assert abs(hi - 40 * np.sqrt(200 / 255)) < 3.0 and lo < 0.6 * hi  # photon noise grows with the light


def test_light_changes_map_grey_levels_as_stated(scene):
    rng = np.random.default_rng(0)
    x = scene.astype(float)
    np.testing.assert_allclose(C.Brightness(0.4).image(scene, rng), x * 0.6, atol=0.51)
    low = C.Contrast(0.5).image(scene, rng).astype(float)
    assert abs(low.mean() - x.mean()) < 0.6 and abs(low.std() - 0.5 * x.std()) < 0.5
    ramp = np.tile(np.arange(256, dtype=np.uint8)[None, :, None], (4, 1, 3))
    dark = C.Gamma(1.0).image(ramp, rng)
    assert dark[0, 0, 0] == 0 and dark[0, 255, 0] == 255 and dark[0, 128, 0] == 64
    dim = C.DimLight(0.4).image(scene, rng).astype(float)
    assert abs(dim.mean() - 0.6 * x.mean()) < 0.6 and abs(dim.std() - 0.36 * x.std()) < 0.5


def test_a_lens_disc_sits_where_the_seed_puts_it_and_leaves_the_rest(scene):
    rng = np.random.default_rng(0)
    occluder = drawn(C.Occluder(0.15), seed=4)
    out = occluder.image(scene, rng)
    cy, cx = (int(v * 96) for v in occluder._centre)
    assert abs(int(out[cy, cx, 0]) - 20) <= 1
    far = occluder.disc(scene.shape) == 0
    np.testing.assert_array_equal(out[far], scene[far])
    assert drawn(C.Occluder(0.15), seed=5)._centre != occluder._centre
    smear = drawn(C.Smear(0.2), seed=4)
    smeared = smear.image(scene, rng)
    inside = smear.disc(scene.shape) == 1
    np.testing.assert_array_equal(smeared[smear.disc(scene.shape) == 0], scene[smear.disc(scene.shape) == 0])
    assert np.abs(smeared[inside].astype(float) - scene[inside]).mean() > 5


def test_jpeg_loses_more_the_lower_the_quality(scene):
    rng = np.random.default_rng(0)
    errors = [np.abs(C.Jpeg(s).image(scene, rng).astype(float) - scene).mean() for s in (20.0, 80.0, 97.0)]
    assert 0 < errors[0] < errors[1] < errors[2]


def test_combinations_apply_their_parts_and_stay_out_of_collection_mixes():
    combo = make_variant("combined/defocus_blur+action_noise", task="push")
    assert isinstance(combo, Combined) and [p.name for p in combo.parts] == [
        "defocus_blur/continuous",
        "action_noise/continuous",
    ]
    assert combo.parts[1].strength == 0.2  # push's own action noise, as the part's spec says
    with pytest.raises(ValueError, match="takes none"):
        make_variant("combined/defocus_blur+action_noise", strength=1.0)
    with pytest.raises(ValueError, match="at least two parts"):
        Combined(parts=(C.Jpeg(50.0),))

    class Env:  # PerturbedEnv only checks the schedules against the horizon here
        max_steps = 200

    env = PerturbedEnv(Env(), combo)
    assert [p.name for p in env.perturbations] == [p.name for p in combo.parts]
    assert not set(CORRUPTION_VARIANTS) & set(TABLE1_VARIANTS)
    assert make_variant("jpeg").name == "jpeg/continuous" and make_variant("jpeg", 50.0).strength == 50.0


def test_a_camera_knock_moves_the_view_from_its_step_on_and_the_same_seed_knocks_the_same_way():
    from vlashield.envs import EnvConfig, MetaWorldTaskEnv

    env = MetaWorldTaskEnv(EnvConfig(task="push", cameras=("corner", "gripperPOV")))

    def views(variant, seed=3):
        perturbed = PerturbedEnv(
            env, make_variant(variant, 10.0) if variant != "nominal" else make_variant(variant)
        )
        obs, _ = perturbed.reset(seed)
        out = []
        for t in range(42):
            if t in (39, 41):
                out.append({c: np.asarray(obs["images"][c]).copy() for c in ("corner", "gripperPOV")})
            obs, *_ = perturbed.step(np.zeros(4))
        return out

    (nominal_before, nominal_after), (knocked_before, knocked_after) = (
        views("nominal"),
        views("camera_knock/step40"),
    )
    for camera in ("corner", "gripperPOV"):
        np.testing.assert_array_equal(knocked_before[camera], nominal_before[camera])  # step 39: not yet
        assert np.abs(knocked_after[camera].astype(float) - nominal_after[camera]).mean() > 5  # step 41
    np.testing.assert_array_equal(views("camera_knock/step40")[1]["corner"], knocked_after["corner"])
    env.close()
