import numpy as np
import pytest

import vlashield.envs as E
from vlashield.policies import ScriptedExpert
from vlashield.rollout.episode import run_episode


def test_images_render_lazily_and_refuse_when_stale(make_env):
    env = make_env("push")
    obs, _ = env.reset(0)
    kept, _ = env.reset(1)
    image = kept["images"]["corner"]  # rendered now, for seed 1's state
    env.step(np.zeros(4))
    np.testing.assert_array_equal(kept["images"]["corner"], image)  # cached: still the old frame
    with pytest.raises(RuntimeError, match="moved on"):
        obs["images"]["corner"]  # never rendered, and the state has changed since


def test_digests_render_only_what_the_policy_looked_at(make_env):
    """keep_digests renders nothing itself: a policy that looks every third step leaves the other
    steps unrendered ("state:-"), and the digests of what it saw match a run that looked at every step."""
    from vlashield.rollout.episode import same_observation

    class LooksEvery:
        def __init__(self, every: int):
            self.every, self.t = every, 0

        def reset(self, seed):
            self.t = 0

        def select_action(self, obs):
            if self.t % self.every == 0:
                np.asarray(obs["images"]["corner"])
            self.t += 1
            return np.zeros(4)

    env = make_env("push", max_steps=9)
    sparse, dense = (run_episode(env, LooksEvery(k), seed=2, keep_digests=True).observations for k in (3, 1))
    assert [d.endswith(":-") for d in sparse] == [t % 3 != 0 for t in range(9)]
    assert not any(d.endswith(":-") for d in dense)
    assert all(same_observation(a, b) for a, b in zip(sparse, dense))
    assert sparse[::3] == dense[::3]


def test_same_seed_same_goal_and_instruction(make_env):
    a, b = make_env("pick-place"), make_env("pick-place")
    oa, ia = a.reset(17)
    ob, ib = b.reset(17)
    np.testing.assert_array_equal(ia["layout"], ib["layout"])
    np.testing.assert_array_equal(oa["images"]["corner"], ob["images"]["corner"])
    assert oa["instruction"] == ob["instruction"]
    _, ic = a.reset(18)
    assert not np.allclose(ia["layout"], ic["layout"])


def test_fresh_layout_per_seed(make_env):
    env = make_env("push", render=False)
    layouts = {tuple(np.round(env.reset(5000 + s)[1]["layout"], 6)) for s in range(50)}
    assert len(layouts) == 50


def test_goal_marker_rendered_at_new_position(make_env):
    # the first frame after a seeded reset shows the stale goal unless mj_forward runs.
    env = make_env("push")
    env.reset(1)
    first = env.reset(2)[0]["images"]["corner"]
    again = make_env("push").reset(2)[0]["images"]["corner"]
    np.testing.assert_array_equal(first, again)


def test_free_goal_marker_drawn_large_enough_to_read(make_env):
    def goal_pixels(env):  # push's goal marker is pure green (0, 0.8, 0), unlike anything else in view
        image = env.reset(3)[0]["images"]["corner"].astype(int)
        return int(((image[..., 1] > 90) & (image[..., 0] < 60) & (image[..., 2] < 60)).sum())

    env = make_env("push", image_size=96)
    goal = env.env.model.site("goal").id
    assert env.env.model.site_size[goal, 0] == E.get_task("push").goal_marker_radius == 0.04
    enlarged = goal_pixels(env)
    env.env.model.site_size[goal, 0] = 0.02  # Meta-World's own marker
    assert enlarged >= 3 * goal_pixels(env) > 0
    drawer = make_env("drawer-open", render=False).env.model
    assert drawer.site_size[drawer.site("goal").id, 0] == 0.02  # fixture tasks keep theirs


def test_policy_sees_only_proprioception(make_env):
    obs, _ = make_env("push").reset(0)
    assert obs["state"].shape == (4,)
    np.testing.assert_allclose(obs["state"], obs["privileged"][:4], rtol=1e-6)
    assert set(obs) == {"images", "state", "instruction", "task", "privileged"}
    assert obs["instruction"] in E.get_task("push").instructions


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "fly-to-moon"}, "unknown task"),
        ({"task": "push", "image_size": 4}, "image_size"),
        ({"task": "push", "cameras": ("nope",)}, "unknown camera"),
        ({"task": "push", "max_steps": 0}, "max_steps"),
    ],
)
def test_bad_env_config(kwargs, message):
    with pytest.raises(ValueError, match=message):
        E.MetaWorldTaskEnv(E.EnvConfig(**kwargs))


def test_bad_actions_rejected(make_env):
    env = make_env("push", render=False)
    env.reset(0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))


def test_horizon_truncates(make_env):
    env = make_env("push", render=False, max_steps=5)
    env.reset(0)
    flags = [env.step(np.zeros(4))[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.zeros(4))


def test_snapshot_restore_replays_exactly(make_env):
    env = make_env("pick-place", "action_noise/continuous", strength=0.5)
    traj = run_episode(env, ScriptedExpert("pick-place"), seed=4, keep_snapshots=True)
    k = 5  # the most steps left to drift over
    inner = env.env
    inner.restore(traj.snapshots[k])
    np.testing.assert_array_equal(inner.observe()["state"], traj.states[k])
    for t in range(k, traj.length):
        _, _, terminated, _, _ = inner.step(traj.executed_actions[t])
        # bit for bit: a restore that is only close drifts apart ~100 steps later (contacts amplify it)
        np.testing.assert_array_equal(inner.physics_signals().tcp, traj.signals[t].tcp)
        np.testing.assert_array_equal(inner.physics_signals().object_pos, traj.signals[t].object_pos)
    assert terminated == traj.success


def test_scripted_expert_solves_every_task(make_env):
    for task in E.DEFAULT_TASKS:
        env = make_env(task, render=False)
        assert run_episode(env, ScriptedExpert(task), seed=0).success, task
