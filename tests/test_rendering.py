import sys

import numpy as np
import pytest

import vlashield.envs as E
from vlashield.envs import rendering


def test_headless_backend_chosen_and_renders(make_env):
    assert E.GL_BACKEND in ("egl", "osmesa")
    env = make_env("push", image_size=64)
    obs, _ = env.reset(3)
    img = obs["images"]["corner"]
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    assert img.std() > 10  # a real scene, not a blank buffer


def test_images_are_right_way_up(make_env):
    # The corner camera sees the wooden table in the lower half of the frame and the wall above it.
    img = make_env("push", image_size=96).reset(0)[0]["images"]["corner"].astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    wood = (r - b > 25) & (g - b > 8)  # brown: red and green well above blue (the red arm has low green)
    assert wood[48:].mean() > 0.4 > 0.05 > wood[:48].mean()


def test_fast_settings_applied(make_env):
    m = make_env("push").env.model
    assert m.light_castshadow.sum() == 0 and m.mat_reflectance.sum() == 0 and m.vis.quality.offsamples == 0


def test_no_backend_gives_clear_error(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco")
    monkeypatch.setattr(rendering, "_backend_works", lambda name: (False, f"{name} missing"))
    with pytest.raises(rendering.RenderBackendError, match="libosmesa6"):
        rendering.ensure_gl_backend()


def test_user_backend_respected(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert rendering.ensure_gl_backend() == "osmesa"


def test_speed_measurement_renders_every_step(monkeypatch):
    from vlashield.rollout.check import measure_steps_per_s

    calls = []
    real = rendering.CameraRenderer.render
    monkeypatch.setattr(
        rendering.CameraRenderer, "render", lambda self, d, c: calls.append(c) or real(self, d, c)
    )
    measure_steps_per_s(E.EnvConfig(task="push", image_size=48, cameras=("corner", "gripperPOV")), steps=7)
    assert len(calls) == 14  # one frame per camera per timed step (images are otherwise lazy)


@pytest.mark.parametrize(
    "first",
    ["vlashield.policies.tinyvla", "vlashield.policies", "vlashield.correction.phase2", "vlashield.envs"],
)
def test_environments_render_whatever_vlashield_module_is_imported_first(first):
    """A user's three lines may import the policy before the environments: rendering must still work."""
    import os
    import subprocess

    code = (
        f"import {first}\n"
        "import numpy as np\n"
        "from vlashield.envs import EnvConfig, MetaWorldTaskEnv\n"
        "obs, _ = MetaWorldTaskEnv(EnvConfig(task='push')).reset(0)\n"
        "assert np.asarray(obs['images']['corner']).std() > 0\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
