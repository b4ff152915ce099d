import numpy as np
import pytest

import vlashield.envs as E
from vlashield.envs.perturbations import Schedule

from .helpers import rendered, rollout_actions

ACTIONS = np.tile([0.2, 0.1, -0.1, 0.3], (12, 1))  # small, so noise never hits the clip at +-1


def run_pair(make_env, variant, task="push", seed=3, actions=ACTIONS, strength=None):
    nominal = make_env(task)
    perturbed = make_env(task, variant, strength=strength)
    first_n = rendered(nominal.reset(seed)[0])
    first_p = rendered(perturbed.reset(seed)[0])
    steps_n = rollout_actions(nominal, seed, actions)[1]
    steps_p = rollout_actions(perturbed, seed, actions)[1]
    return first_n, steps_n, nominal, first_p, steps_p, perturbed


def test_variants_cover_table1():
    families = {}
    for name in E.TABLE1_VARIANTS:
        families.setdefault(E.VARIANTS[name].family, []).append(name)
    # past Table 1, not in collection mixes: the mid-episode blur, the corruption suite and the
    # action-expert-domain variants
    past = {"image_blur/onset20", *E.CORRUPTION_VARIANTS, *E.ACTION_DOMAIN_VARIANTS}
    assert set(E.VARIANTS) - set(E.TABLE1_VARIANTS) == past
    assert E.make_variant("image_blur/onset20").schedule.start == 20
    assert {k: len(v) for k, v in families.items()} == {
        "nominal": 1,
        "action_noise": 4,
        "joint_noise": 2,
        "image_blur": 4,
        "camera_shift": 1,
    }
    assert sum(len(v) for k, v in families.items() if k != "nominal") == 11
    stages = {E.FAMILIES[f].stage for f in ("action_noise", "joint_noise")}
    assert stages == {"action_expert"}
    assert {E.FAMILIES[f].stage for f in ("image_blur", "camera_shift")} == {"vision_upstream"}


def test_action_noise_changes_only_executed_actions(make_env):
    o0, steps_n, _, p0, steps_p, _ = run_pair(make_env, "action_noise/continuous")
    np.testing.assert_array_equal(o0["images"]["corner"], p0["images"]["corner"])  # nothing before acting
    for (_, info_p), a in zip(steps_p, ACTIONS):
        assert info_p["perturbed"]
        assert not np.allclose(info_p["executed_action"], a)
    for (_, info_n), a in zip(steps_n, ACTIONS):
        np.testing.assert_array_equal(info_n["executed_action"], a)
    assert not np.allclose(steps_n[-1][0]["state"], steps_p[-1][0]["state"])  # the arm went elsewhere


def test_joint_noise_changes_arm_qpos_only(make_env):
    actions = np.tile([0.2, 0.1, -0.1, 0.3], (25, 1))
    _, steps_n, env_n, _, steps_p, env_p = run_pair(make_env, "joint_noise/intermittent", actions=actions)
    for _, info in steps_p:
        np.testing.assert_array_equal(info["executed_action"], actions[0])  # actions untouched
    # Kicks start at step 20: identical before it, different right after.
    np.testing.assert_array_equal(steps_n[19][0]["privileged"], steps_p[19][0]["privileged"])
    assert not np.allclose(steps_n[20][0]["privileged"][:3], steps_p[20][0]["privileged"][:3])
    assert [i["perturbed"] for _, i in steps_p] == [t == 20 for t in range(25)]
    np.testing.assert_array_equal(env_n.env.model.cam_pos, env_p.env.model.cam_pos)


def test_joint_noise_edits_qpos_directly(make_env):
    env = make_env("push", "joint_noise/intermittent")
    env.reset(0)
    inner = env.env
    before = inner.data.qpos.copy()
    p = env.perturbations[0]
    p.physics(inner, p.rng(0, 20))
    changed = np.flatnonzero(inner.data.qpos != before)
    assert set(changed) == set(inner.arm_qpos_idx)


def test_image_blur_changes_only_images(make_env):
    o0, steps_n, _, p0, steps_p, _ = run_pair(make_env, "image_blur/continuous")
    assert np.abs(o0["images"]["corner"].astype(int) - p0["images"]["corner"]).mean() > 1
    assert p0["images"]["corner"].std() < o0["images"]["corner"].std()  # blur removes contrast
    for (on, _), (op, _) in zip(steps_n, steps_p):
        np.testing.assert_array_equal(on["privileged"], op["privileged"])


def test_camera_shift_moves_camera_only(make_env):
    o0, steps_n, env_n, p0, steps_p, env_p = run_pair(make_env, "camera_shift/continuous")
    assert not np.array_equal(o0["images"]["corner"], p0["images"]["corner"])
    cid = env_p.env.model.camera("corner").id
    assert not np.allclose(env_p.env.model.cam_pos[cid], env_n.env.model.cam_pos[cid])
    np.testing.assert_array_equal(steps_n[-1][0]["privileged"], steps_p[-1][0]["privileged"])
    # The nominal pose comes back when the same model is observed unperturbed.
    unperturbed = env_p.env.reset(3)[0]["images"]["corner"]
    np.testing.assert_array_equal(env_p.env.model.cam_pos, env_n.env.model.cam_pos)
    np.testing.assert_array_equal(unperturbed, o0["images"]["corner"])


def test_camera_shift_turns_wrist_camera_about_its_mount(make_env):
    cams = ("corner", "gripperPOV")
    nominal = make_env("push", cameras=cams)
    shifted = make_env("push", "camera_shift/continuous", cameras=cams)
    o_n, o_s = nominal.reset(3)[0], shifted.reset(3)[0]
    assert np.abs(o_n["images"]["gripperPOV"].astype(int) - o_s["images"]["gripperPOV"]).mean() > 1
    cid = shifted.env.model.camera("gripperPOV").id
    assert shifted.env.model.cam_bodyid[cid] != 0  # mounted on the hand
    # Its offset from the hand is kept (an orbit about the table would fling it off the arm).
    np.testing.assert_array_equal(shifted.env.model.cam_pos[cid], nominal.env.model.cam_pos[cid])
    np.testing.assert_array_equal(shifted.env.data.cam_xpos[cid], nominal.env.data.cam_xpos[cid])
    assert not np.allclose(shifted.env.data.cam_xmat[cid], nominal.env.data.cam_xmat[cid])


@pytest.mark.parametrize(
    "variant",
    [
        "action_noise/intermittent50",
        "joint_noise/continuous",
        "image_blur/intermittent100",
        "camera_shift/continuous",
    ],
)
def test_realisation_fixed_by_seed(make_env, variant):
    a = make_env("pick-place", variant)
    b = make_env("pick-place", variant)
    last_a = rollout_actions(a, 9, ACTIONS)[0]
    last_b = rollout_actions(b, 9, ACTIONS)[0]
    np.testing.assert_array_equal(last_a["images"]["corner"], last_b["images"]["corner"])
    np.testing.assert_array_equal(last_a["privileged"], last_b["privileged"])


def test_noise_draws_do_not_depend_on_actions(make_env):
    env = make_env("push", "action_noise/continuous", strength=0.1)
    _, steps1 = rollout_actions(env, 5, ACTIONS)
    _, steps2 = rollout_actions(env, 5, -ACTIONS)
    noise1 = np.array([i["executed_action"] for _, i in steps1]) - ACTIONS
    noise2 = np.array([i["executed_action"] for _, i in steps2]) + ACTIONS
    np.testing.assert_allclose(noise1, noise2, atol=1e-12)
    _, steps3 = rollout_actions(env, 6, ACTIONS)
    assert not np.allclose(noise1, np.array([i["executed_action"] for _, i in steps3]) - ACTIONS)


def test_windowed_variant_ends_at_cutoff():
    p = E.make_variant("action_noise/intermittent50")
    active = [p.active(t) for t in range(200)]
    assert any(active[:50]) and not any(active[50:])
    assert active[:20] == [True] * 10 + [False] * 10


def test_bad_perturbation_configs(make_env):
    with pytest.raises(ValueError, match="strength"):
        E.make_variant("image_blur", strength=-1.0)
    with pytest.raises(ValueError, match="unknown perturbation variant"):
        E.make_variant("earthquake")
    with pytest.raises(ValueError, match="horizon"):
        E.PerturbedEnv(
            E.MetaWorldTaskEnv(E.EnvConfig(task="push", render=False, max_steps=80)),
            E.make_variant("image_blur/intermittent100"),
        )
    with pytest.raises(ValueError, match="stop"):
        Schedule(start=10, stop=5)


def test_state_perturbations_change_only_the_state_the_policy_reads(make_env):
    actions = np.tile([0.2, 0.1, -0.1, 0.3], (6, 1))
    for variant, strength in (("state_bias/continuous", 0.05), ("state_noise/continuous", 0.02)):
        _, steps_n, _, _, steps_p, _ = run_pair(make_env, variant, actions=actions, strength=strength)
        offsets = []
        for (obs_n, info_n), (obs_p, info_p) in zip(steps_n, steps_p):
            np.testing.assert_array_equal(obs_n["privileged"], obs_p["privileged"])  # the world is true
            np.testing.assert_array_equal(info_n["executed_action"], info_p["executed_action"])
            np.testing.assert_array_equal(obs_n["images"]["corner"], obs_p["images"]["corner"])
            assert obs_p["state"][3] == obs_n["state"][3]  # the gripper reading untouched
            offsets.append(obs_p["state"][:3] - obs_n["state"][:3])
        offsets = np.asarray(offsets)
        if variant.startswith("state_bias"):  # one offset of the strength's norm, the whole episode
            np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), strength, rtol=1e-4)
            np.testing.assert_allclose(offsets, offsets[:1].repeat(len(offsets), 0), atol=1e-6)
        else:  # fresh noise every step, of about the strength's spread
            assert not np.allclose(offsets[0], offsets[1])
            assert 0.2 * strength < offsets.std() < 3 * strength
    assert E.make_variant("state_bias/continuous").stage == "action_expert"


def test_grasp_slip_opens_the_gripper_for_its_steps_from_an_onset_drawn_per_episode(make_env):
    actions = np.tile([0.0, 0.0, 0.0, 1.0], (100, 1))  # gripper closed throughout
    env = make_env("pick-place", "grasp_slip/continuous", strength=7)
    onsets = set()
    for seed in (1, 2, 3):
        _, steps = rollout_actions(env, seed, actions)
        opened = [t for t, (_, info) in enumerate(steps) if info["executed_action"][3] == -1.0]
        assert len(opened) == 7 and opened == list(range(opened[0], opened[0] + 7)) and 30 <= opened[0] < 80
        assert all(info["executed_action"][3] == 1.0 for t, (_, info) in enumerate(steps) if t not in opened)
        onsets.add(opened[0])
    assert len(onsets) > 1


def test_a_grasp_slip_opens_the_gripper_of_the_simulator_it_runs_in():
    """The gripper's index is read from the environment's declared action space (LIBERO's is 6, not
    Meta-World's 3); an action space with no gripper is refused."""
    from types import SimpleNamespace

    from vlashield.envs.actions import LIBERO_ACTIONS, ActionSpec

    slip = E.make_variant("grasp_slip/continuous")
    slip.on_reset(SimpleNamespace(action_space=LIBERO_ACTIONS), 4)
    assert slip.action(np.ones(7), np.random.default_rng(0)).tolist() == [1.0] * 6 + [-1.0]
    with pytest.raises(ValueError, match="needs a gripper"):
        slip.on_reset(SimpleNamespace(action_space=ActionSpec(7)), 4)


def test_policies_declare_their_action_space_and_none_is_guessed_from_the_action_size():
    """TinyVLA's config names its space (checked against its action size); a policy that declares none is
    generic, even with LIBERO's 7-d actions."""
    import dataclasses

    import torch

    from vlashield.envs.actions import LIBERO_ACTIONS, METAWORLD_ACTIONS
    from vlashield.policies.hooked import HookedPolicy
    from vlashield.policies.tinyvla import TinyVLAConfig

    assert TinyVLAConfig().action_space == "metaworld"
    with pytest.raises(ValueError, match="the metaworld action space has 4-d actions, not 7-d"):
        dataclasses.replace(TinyVLAConfig(), action_dim=7).validate()
    with pytest.raises(ValueError, match="unknown action space 'mujoco'"):
        dataclasses.replace(TinyVLAConfig(), action_space="mujoco").validate()
    predict = lambda batch, noise: noise  # noqa: E731
    generic = HookedPolicy(torch.nn.Linear(1, 1), {}, predict, chunk_shape=(8, 7), n_action_steps=4)
    assert generic.action_space.name == "generic" and generic.action_space.gripper is None
    declared = HookedPolicy(torch.nn.Linear(1, 1), {}, predict, chunk_shape=(8, 7), n_action_steps=4,
                            action_space=LIBERO_ACTIONS)  # fmt: skip
    assert declared.action_space.gripper == 6 != METAWORLD_ACTIONS.gripper


def test_a_policy_is_refused_on_another_simulator_s_tasks():
    """The shipped TinyVLA declares Meta-World's actions: a LIBERO task is refused before its scene is
    built (LIBERO need not be installed to say so)."""
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.episode import observed_env

    with pytest.raises(ValueError, match="acts in metaworld actions, and libero_goal/1 is a libero task"):
        observed_env("libero_goal/1", load_policy("pretrained"))


def test_an_action_noise_burst_ends():
    burst = E.make_variant("action_noise/burst20")
    assert [t for t in range(100) if burst.active(t)] == list(range(20, 50))
