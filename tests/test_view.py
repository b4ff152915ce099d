"""View rectification: the rotation warp, estimating a known turn and a known blur, deblurring, calibrate /
rectify, the artifact."""

import json

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from vlashield.rectification.deblur import Blur, detail, estimate_blur, mask_interior, wiener_deconvolve
from vlashield.rectification.turn import rotation_matrix, warp_rotation
from vlashield.rectification.view import ViewConfig, ViewRectifier

FOVY = 90.0


@pytest.fixture(scope="module")
def scene():
    """A smooth random texture (96, 96, 3) uint8: the reference view of one camera."""
    noise = np.random.default_rng(0).uniform(0, 255, (96, 96, 3))
    smooth = gaussian_filter(noise, sigma=(3, 3, 0))
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min()) * 255
    return smooth.round().astype(np.uint8)


def turned(image: np.ndarray, degrees) -> np.ndarray:
    """``image`` as the same camera turned by ``degrees`` (x, y, z) sees it (uncovered pixels black)."""
    chw = torch.from_numpy(image).permute(2, 0, 1).float()
    out, _ = warp_rotation(chw, torch.tensor(np.radians(degrees), dtype=torch.float32), FOVY)
    return out.round().clamp(0, 255).byte().permute(1, 2, 0).numpy()


def blurred(image: np.ndarray, sigma: float) -> np.ndarray:
    """``image`` blurred as the ``image_blur`` perturbation does (reflect borders, rounded to uint8)."""
    out = np.rint(gaussian_filter(image.astype(np.float32), (sigma, sigma, 0)))
    return np.clip(out, 0, 255).astype(np.uint8)


def rectifier(scene, **config) -> ViewRectifier:
    cfg = ViewConfig(**({"cameras": ("cam",), "blur_cameras": ("cam",)} | config))
    return ViewRectifier(
        cfg, {"push": {"cam": scene}}, {"push": {"cam": np.ones(scene.shape[:2], bool)}}, {"cam": FOVY}
    )


def test_warp_with_zero_angles_is_the_identity(scene):
    np.testing.assert_array_equal(turned(scene, (0.0, 0.0, 0.0)), scene)
    r = rotation_matrix(torch.tensor([0.1, -0.2, 0.3]))
    np.testing.assert_allclose((r @ r.T).numpy(), np.eye(3), atol=1e-6)


@pytest.mark.parametrize("degrees", [(0.0, 0.0, 12.0), (5.0, -4.0, 8.0)])
def test_estimate_recovers_a_known_turn(scene, degrees):
    """The estimate R_b turns the view back: R_b = R_a^T, to within half a degree per axis."""
    view = rectifier(scene)
    angles, loss = view.estimate("push", "cam", turned(scene, degrees))
    truth = rotation_matrix(torch.tensor(np.radians(degrees), dtype=torch.float32)).T
    error = rotation_matrix(torch.tensor(angles, dtype=torch.float32)) @ truth.T  # identity if exact
    assert np.degrees(np.arccos(np.clip((torch.trace(error).item() - 1) / 2, -1, 1))) < 0.5
    assert loss < 0.01


@pytest.mark.slow
def test_a_larger_image_is_turned_back_by_the_angles_estimated_at_the_working_size(scene):
    """A 192 px view is estimated on its 96 px downsampling: the same turn, to within half a degree."""
    big = np.repeat(np.repeat(scene, 2, axis=0), 2, axis=1)
    angles, _ = rectifier(big).estimate("push", "cam", turned(big, (5.0, -4.0, 8.0)))
    small, _ = rectifier(scene).estimate("push", "cam", turned(scene, (5.0, -4.0, 8.0)))
    np.testing.assert_allclose(np.degrees(angles), np.degrees(small), atol=0.5)
    full, _ = rectifier(big, work_size=192).estimate("push", "cam", turned(big, (5.0, -4.0, 8.0)))
    np.testing.assert_allclose(np.degrees(angles), np.degrees(full), atol=0.5)


def test_calibrate_leaves_an_unturned_camera_and_rectify_turns_a_turned_one_back(scene):
    view = rectifier(scene)
    assert view.calibrate("push", {"cam": scene, "other": scene[::-1]}) == {}
    image = turned(scene, (0.0, 0.0, 12.0))
    found = view.calibrate("push", {"cam": image})
    assert set(found) == {"cam"}
    fixed = view.rectify("push", {"cam": image, "other": scene}, found)
    assert set(fixed) == {"cam", "other"} and fixed["other"] is scene  # unwatched cameras pass through
    before = np.abs(image.astype(float) - scene).mean()
    after = np.abs(fixed["cam"].astype(float) - scene).mean()
    assert after < before / 4
    assert fixed["cam"].dtype == np.uint8 and fixed["cam"].shape == scene.shape
    # below the threshold nothing is turned back
    assert rectifier(scene, min_degrees=20.0).calibrate("push", {"cam": image}) == {}


def test_round_trip_and_bad_input(scene, tmp_path):
    view = rectifier(scene)
    view.save_pretrained(tmp_path / "v")
    loaded = ViewRectifier.from_pretrained(tmp_path / "v")
    np.testing.assert_array_equal(loaded.references["push"]["cam"], scene)
    assert loaded.fovy == {"cam": FOVY} and loaded.config == view.config
    old = tmp_path / "v" / "view.json"  # saved before blurs were undone: no blur_cameras, none deblurred
    meta = json.loads(old.read_text())
    del meta["config"]["blur_cameras"]
    old.write_text(json.dumps(meta))
    assert ViewRectifier.from_pretrained(tmp_path / "v").config.blur_cameras == ()
    with pytest.raises(ValueError, match="not 'reach'"):
        view.estimate("reach", "cam", scene)
    with pytest.raises(ValueError, match="does not match the reference"):
        view.estimate("push", "cam", scene[:48])
    with pytest.raises(ValueError, match="no field of view"):
        cfg = ViewConfig(cameras=("cam", "wrist"), blur_cameras=())
        ViewRectifier(cfg, {"push": {"cam": scene}}, {}, {"cam": FOVY})
    with pytest.raises(ValueError, match="name no camera"):
        ViewConfig(cameras=(), blur_cameras=()).validate()
    with pytest.raises(ValueError, match="min_sigma < max_sigma"):
        ViewConfig(cameras=("cam",), min_sigma=20.0).validate()
    weights = tmp_path / "v" / "view.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        ViewRectifier.from_pretrained(tmp_path / "v")


@pytest.fixture(scope="module")
def detailed():
    """A (96, 96, 3) uint8 scene with detail at every scale: smooth noise plus fine noise."""
    rng = np.random.default_rng(1)
    coarse = gaussian_filter(rng.uniform(0, 255, (96, 96, 3)), sigma=(4, 4, 0))
    fine = gaussian_filter(rng.uniform(-1, 1, (96, 96, 3)), sigma=(0.7, 0.7, 0))
    image = (coarse - coarse.min()) / np.ptp(coarse) * 200 + 25 + 60 * fine
    return np.clip(image, 0, 255).round().astype(np.uint8)


@pytest.mark.parametrize("sigma", [3.0, 8.0, 12.0])
def test_estimate_blur_finds_a_known_gaussian_blur_and_wiener_undoes_much_of_it(detailed, sigma):
    mask = np.ones((96, 96), bool)
    image = blurred(detailed, sigma)
    found, explained = estimate_blur(image, detailed, mask, 16.0)
    assert found.kind == "gaussian" and abs(found.size - sigma) <= 0.5 and explained > 0.9
    assert estimate_blur(detailed, detailed, mask, 16.0) == (None, 0.0)  # nothing beats no blur
    coarse = lambda x: gaussian_filter(x.astype(float), (4, 4, 0))  # noqa: E731 - the layout, not the detail
    before = np.abs(coarse(image) - coarse(detailed)).mean()
    after = np.abs(coarse(wiener_deconvolve(image, Blur("gaussian", sigma), 1e-3)) - coarse(detailed)).mean()
    assert after < 0.6 * before  # the coarse layout comes back (the finest detail cannot)
    assert detail(image) < detail(detailed) / 20
    with pytest.raises(ValueError, match="does not match the reference"):
        estimate_blur(image[:48], detailed, mask, 16.0)
    with pytest.raises(ValueError, match="keeps no pixel"):
        estimate_blur(image, detailed, ~mask, 16.0)


@pytest.mark.parametrize("outside", [0, 255])
def test_estimate_blur_is_not_pulled_by_what_the_mask_leaves_out(detailed, outside):
    """Two thirds of the view changed with the layout (masked out, filled black or white): the blur
    carries that into the masked pixels near the edge, which the estimate leaves out."""
    scene, mask = detailed.copy(), np.ones((96, 96), bool)
    scene[:, :62], mask[:, :62] = outside, False
    for sigma in (3.0, 6.0, 12.0):
        assert estimate_blur(blurred(scene, sigma), detailed, mask, 16.0)[0] == Blur("gaussian", sigma)
    whole = ((gaussian_filter(detailed.astype(np.float32), (12, 12, 0)) - blurred(scene, 12)) ** 2).sum(-1)
    assert whole[mask].mean() > 10 * whole[mask_interior(mask, 16.0)].mean()  # the edge is what misleads
    np.testing.assert_array_equal(mask_interior(np.ones((96, 96), bool), 16.0), np.ones((96, 96), bool))
    thin = np.zeros((96, 96), bool)
    thin[:, :3] = True  # no pixel 99% inside at any reach: the whole mask
    np.testing.assert_array_equal(mask_interior(thin, 16.0), thin)


def test_fit_view_deblurs_on_a_simulator_without_fields_of_view(detailed, monkeypatch):
    """Deblurring needs only first images (a simulator without fields of view); turning back needs one."""
    from types import SimpleNamespace

    from vlashield.rectification.view import fit_view

    class Env:  # first images of a layout-free scene, no camera_fovy
        config = SimpleNamespace(cameras=("cam",))

        def reset(self, seed):
            return {"images": {"cam": detailed}}, {}

        def close(self):
            pass

    monkeypatch.setattr("vlashield.rollout.episode.observed_env", lambda task, policy: Env())
    policy = SimpleNamespace(observation=SimpleNamespace(cameras=("cam",)))
    view = fit_view(policy, ["t"], ViewConfig(fit_episodes=2))  # a simulator that cannot say: no turns
    assert view.config.blur_cameras == ("cam",) and view.config.cameras == () and view.fovy == {}
    assert abs(view.calibrate("t", {"cam": blurred(detailed, 8.0)})["cam"].blur.size - 8.0) <= 0.5
    with pytest.raises(ValueError, match="turning cameras back needs"):
        fit_view(policy, ["t"], ViewConfig(cameras=("cam",), fit_episodes=2))


def test_fit_view_turns_back_the_policy_s_mounted_cameras_by_default(detailed, monkeypatch):
    """Unset, the cameras to turn back are those the simulator says ride a body (the wrist camera)."""
    from types import SimpleNamespace

    from vlashield.rectification.view import fit_view

    class Env:
        config = SimpleNamespace(cameras=("fixed", "wrist"))

        def reset(self, seed):
            return {"images": {"fixed": detailed, "wrist": detailed}}, {}

        def camera_mounted(self, camera):
            return camera == "wrist"

        def camera_fovy(self, camera):
            return 45.0

        def close(self):
            pass

    monkeypatch.setattr("vlashield.rollout.episode.observed_env", lambda task, policy: Env())
    policy = SimpleNamespace(observation=SimpleNamespace(cameras=("fixed", "wrist")))
    view = fit_view(policy, ["t"], ViewConfig(fit_episodes=2))
    assert view.config.cameras == ("wrist",) and view.fovy == {"wrist": 45.0}
    assert view.config.blur_cameras == ("fixed", "wrist")
    turned_wrist = {"fixed": detailed, "wrist": turned(detailed, (0.0, 0.0, 12.0))}
    assert set(view.calibrate("t", turned_wrist)) == {"wrist"}
    assert fit_view(policy, ["t"], ViewConfig(cameras=("fixed",), fit_episodes=2)).config.cameras == (
        "fixed",
    )


def test_calibrate_finds_a_blur_deblurs_blurred_images_only_and_not_a_sharp_turned_camera(detailed):
    view = rectifier(detailed)
    image = blurred(detailed, 12.0)
    fixes = view.calibrate("push", {"cam": image})
    fix = fixes["cam"]
    assert set(fixes) == {"cam"} and fix.angles is None and fix.light is None and fix.noise is None
    assert fix.blur.kind == "gaussian" and abs(fix.blur.size - 12.0) <= 0.5
    assert fix.describe() == {"blur": fix.blur.describe(), "gains": {"blur": round(fix.gains[0][1], 3)}}
    fixed = view.rectify("push", {"cam": image}, fixes)["cam"]
    np.testing.assert_array_equal(fixed, wiener_deconvolve(image, fix.blur, fix.nsr))
    # a blur that comes and goes: the sharp images of the episode pass through untouched
    np.testing.assert_array_equal(view.rectify("push", {"cam": detailed}, fixes)["cam"], detailed)
    # a sharp image that does not line up is a turn, not a blur
    found = view.calibrate("push", {"cam": turned(detailed, (0.0, 0.0, 12.0))})
    assert set(found) == {"cam"} and found["cam"].blur is None and found["cam"].angles is not None
    assert view.calibrate("push", {"cam": blurred(detailed, 1.0)}) == {}  # below min_sigma
    assert rectifier(detailed, blur_cameras=()).calibrate("push", {"cam": image}) == {}
    with pytest.raises(ValueError, match="blur_cameras must name"):
        rectifier(detailed, blur_cameras=None)


def test_a_blur_that_begins_mid_episode_is_found_against_the_last_sharp_image_though_the_scene_moved(
    detailed,
):
    """The wrist camera moves between chunks: a pixel-aligned fit against the last sharp image is misled,
    the ring power spectra are not; ``onset`` keeps the last sharp image, finds the drop in detail and the
    blur, and leaves cameras already found blurred alone."""
    from vlashield.rectification.deblur import spectral_sigma

    moved = np.roll(detailed, (3, -4), axis=(0, 1))  # the scene 4 steps later
    for sigma in (6.0, 12.0):
        assert abs(spectral_sigma(blurred(moved, sigma), detailed, 16.0) - sigma) <= 1.0
    assert spectral_sigma(moved, detailed, 16.0) <= 1.0  # moved but sharp: no blur
    misled, _ = estimate_blur(blurred(moved, 6.0), detailed, np.ones((96, 96), bool), 16.0, ("gaussian",))
    assert misled.size > 7.0
    view = rectifier(detailed, onset_ratio=0.05)
    sharp: dict = {}
    assert view.onset({"cam": detailed}, {}, sharp) == {} and sharp["cam"][0] is detailed
    assert view.onset({"cam": moved}, {}, sharp) == {} and sharp["cam"][0] is moved  # sharp: kept as last
    found = view.onset({"cam": blurred(moved, 12.0)}, {}, sharp)
    assert set(found) == {"cam"} and abs(found["cam"].blur.size - 12.0) <= 1.0 and found["cam"].angles is None
    assert detail(blurred(moved, 12.0)) < found["cam"].sharp_detail < detail(moved)
    assert sharp["cam"][0] is moved  # a blurred image never becomes the last sharp one
    assert view.onset({"cam": blurred(moved, 12.0)}, found, sharp) == {}  # already known
    with pytest.raises(ValueError, match="onset_ratio"):
        ViewConfig(cameras=("cam",), onset_ratio=1.0).validate()


def test_fill_gives_the_uncovered_pixels_of_a_turned_back_view_the_reference_s_or_black(scene):
    image = turned(scene, (0.0, 0.0, 12.0))
    fixes = rectifier(scene).calibrate("push", {"cam": image})
    from_reference = rectifier(scene).rectify("push", {"cam": image}, fixes)["cam"]
    black = rectifier(scene, fill="black").rectify("push", {"cam": image}, fixes)["cam"]
    angles = torch.tensor(fixes["cam"].angles, dtype=torch.float32)
    _, inside = warp_rotation(torch.from_numpy(image).permute(2, 0, 1).float(), angles, FOVY)
    uncovered = ~inside.numpy()
    assert 0.02 < uncovered.mean() < 0.5  # a 12-degree roll leaves the corners unseen
    np.testing.assert_array_equal(from_reference[uncovered], scene[uncovered])
    assert not black[uncovered].any()
    np.testing.assert_array_equal(black[~uncovered], from_reference[~uncovered])
    with pytest.raises(ValueError, match="fill must be"):
        ViewConfig(cameras=("cam",), fill="mirror").validate()


class Recorder:
    """A policy that records the wrist image it is given; computes a chunk every 4 steps."""

    def reset(self, seed=None):
        self.seen, self.queued = [], 0

    def select_action(self, obs):
        self.seen.append(obs["images"]["cam"])
        self.queued = (self.queued - 1) % 4
        return np.zeros(4)


def test_a_rectified_policy_sees_what_calibrate_and_rectify_give_and_finds_a_later_blur(scene, detailed):
    from vlashield.rectification.policy import RectifiedPolicy

    view = rectifier(scene)
    image = turned(scene, (0.0, 0.0, 12.0))
    wrapped = RectifiedPolicy(Recorder(), view)
    for _ in range(3):
        wrapped.select_action({"task": "push", "images": {"cam": image}})
    expected = view.rectify("push", {"cam": image}, view.calibrate("push", {"cam": image}))["cam"]
    assert all(np.array_equal(seen, expected) for seen in wrapped.policy.seen)
    assert set(wrapped.trace[0].found) == {"cam"} and wrapped.trace[0].ms > 0
    assert all(e.rectified for e in wrapped.trace) and wrapped.rectified
    wrapped.reset(1)  # a new episode forgets the turn
    wrapped.select_action({"task": "push", "images": {"cam": scene}})
    assert wrapped.policy.seen[0] is scene and not wrapped.rectified
    assert wrapped.trace[0].found == {} and not wrapped.trace[0].rectified and wrapped.trace[0].ms > 0
    # a blur from step 4 on, looked for at chunk steps only (every 4th)
    late = RectifiedPolicy(Recorder(), rectifier(detailed, onset_ratio=0.05))
    late.reset(0)
    for t in range(10):
        image = blurred(detailed, 12.0) if t >= 5 else detailed
        late.select_action({"task": "push", "images": {"cam": image}})
    assert [t for t, e in enumerate(late.trace) if e.found] == [8]  # the chunk step after the blur began
    assert not any(e.rectified for e in late.trace[:8]) and late.trace[8].rectified
    fix = late.episode.fixes["cam"]
    assert fix.blur is not None and abs(fix.blur.size - 12.0) <= 1.5
    np.testing.assert_array_equal(late.policy.seen[7], blurred(detailed, 12.0))  # as given until found
    restored = late.rectifier.restore("push", "cam", blurred(detailed, 12.0), fix)
    np.testing.assert_array_equal(late.policy.seen[9], restored)
    assert not np.array_equal(restored, blurred(detailed, 12.0))
