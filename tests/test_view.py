"""View rectification: the rotation warp, estimating a known turn, calibrate / rectify, the artifact."""

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from vlashield.correction.view import ViewConfig, ViewRectifier, rotation_matrix, warp_rotation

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


def rectifier(scene, **config) -> ViewRectifier:
    cfg = ViewConfig(cameras=("cam",), **config)
    return ViewRectifier(
        cfg, {"push": {"cam": scene}}, {"push": {"cam": np.ones((96, 96), bool)}}, {"cam": FOVY}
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
    with pytest.raises(ValueError, match="not 'reach'"):
        view.estimate("reach", "cam", scene)
    with pytest.raises(ValueError, match="does not match the reference"):
        view.estimate("push", "cam", scene[:48])
    with pytest.raises(ValueError, match="no field of view"):
        ViewRectifier(ViewConfig(cameras=("cam", "wrist")), {"push": {"cam": scene}}, {}, {"cam": FOVY})
    with pytest.raises(ValueError, match="names no camera"):
        ViewConfig(cameras=()).validate()
    weights = tmp_path / "v" / "view.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        ViewRectifier.from_pretrained(tmp_path / "v")
