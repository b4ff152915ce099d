import numpy as np
import pytest

from vlashield.envs.metaworld_env import PhysicsSignals
from vlashield.policies import ScriptedExpert
from vlashield.rollout.episode import Trajectory, run_episode
from vlashield.rollout.labels import (
    BEHAVIOURS,
    FAILURE_TYPES,
    EpisodeOutcome,
    FailureType,
    LabelConfig,
    classify_episode,
    detect_collision,
    detect_drop,
    point_of_no_return,
    stall_onset,
    step_labels,
)
from vlashield.rollout.replay import CounterfactualReplayer, label_trajectory


def make_traj(n, success=False, perturbed=None, **signal_overrides):
    """A constructed trajectory of n steps: signals default to 'nothing happens'."""
    base = dict(
        object_z=np.full(n, 0.02),
        contact=np.zeros(n, bool),
        grasped=np.zeros(n, bool),
        force=np.zeros(n),
        reward=np.zeros(n),
    )
    base.update(signal_overrides)
    signals = [
        PhysicsSignals(
            tcp=np.zeros(3),
            object_pos=np.array([0, 0.6, base["object_z"][t]]),
            gripper=0.0,
            object_contact=bool(base["contact"][t]),
            object_grasped=bool(base["grasped"][t]),
            fixture_force=float(base["force"][t]),
            success=False,
            reward=float(base["reward"][t]),
        )
        for t in range(n)
    ]
    return Trajectory(
        task="pick-place",
        seed=0,
        variant="test",
        instruction="",
        states=np.zeros((n, 4)),
        actions=np.zeros((n, 4)),
        executed_actions=np.zeros((n, 4)),
        perturbed=np.zeros(n, bool) if perturbed is None else perturbed,
        signals=signals,
        success=success,
        max_steps=n,
    )


def test_step_labels_hand_computed():
    out = EpisodeOutcome(False, FailureType.DROP, t_f=5, t_f_rule="event", behaviour="failure")
    lab = step_labels(out, length=8, horizon=2)
    np.testing.assert_array_equal(lab["y"], [0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(lab["ttf"], [5, 4, 3, 2, 1, 0, 0, 0])
    assert set(lab["failure_type"]) == {FAILURE_TYPES.index("drop")}
    ok = step_labels(EpisodeOutcome(True, FailureType.NONE, None, "none", "recovery"), 4, 30)
    assert ok["y"].sum() == 0 and np.isnan(ok["ttf"]).all()
    assert set(ok["behaviour"]) == {BEHAVIOURS.index("recovery")}


def test_drop_detected_on_constructed_trajectory():
    z = np.array([0.02] * 5 + [0.08] * 5 + [0.05, 0.02, 0.02])
    contact = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0], bool)
    traj = make_traj(13, object_z=z, contact=contact, grasped=contact)
    assert detect_drop(traj, LabelConfig()) == 10
    out = classify_episode(traj, LabelConfig(), liftable=True)
    assert (out.failure_type, out.t_f, out.t_f_rule) == (FailureType.DROP, 10, "event")
    # Put down on purpose (still touching when low) is no drop.
    assert (
        detect_drop(make_traj(13, object_z=z, contact=np.ones(13, bool), grasped=contact), LabelConfig())
        is None
    )


def test_collision_and_timeout_types():
    force = np.zeros(20)
    force[7] = 900.0
    assert detect_collision(make_traj(20, force=force), LabelConfig()) == 7
    assert (
        classify_episode(make_traj(20, force=force), LabelConfig(), liftable=False).failure_type
        == "collision"
    )
    cfg = LabelConfig(timeout_rule="stall")
    assert classify_episode(make_traj(20), cfg, liftable=False).failure_type == FailureType.GRASP_MISALIGNMENT
    touch = np.zeros(20, bool)
    touch[[3, 5, 7]] = True
    assert (
        classify_episode(make_traj(20, contact=touch), cfg, liftable=False).failure_type
        == "grasp_imprecision"
    )
    touch[8:15] = True
    assert classify_episode(make_traj(20, contact=touch), cfg, liftable=False).failure_type == "stall"
    assert (
        classify_episode(make_traj(20, contact=touch), cfg, liftable=True).failure_type == "grasp_imprecision"
    )


def test_stall_onset_and_behaviour():
    reward = np.array([0, 1, 2, 4, 6, 6.1, 6.1, 5, 6.2, 6.2])
    traj = make_traj(10, reward=reward)
    assert stall_onset(traj, LabelConfig(stall_tolerance=0.25)) == 4
    perturbed = np.zeros(10, bool)
    perturbed[2] = True
    assert (
        classify_episode(
            make_traj(10, success=True, perturbed=perturbed), LabelConfig(), liftable=False
        ).behaviour
        == "recovery"
    )
    assert classify_episode(make_traj(10, success=True), LabelConfig(), liftable=False).behaviour == "success"


@pytest.mark.parametrize("boundary", [0, 1, 17, 63, 64])
def test_point_of_no_return_bisection(boundary):
    calls = []
    found = point_of_no_return(64, lambda t: calls.append(t) or t < boundary)
    assert found == boundary
    assert len(calls) <= 7


def test_bad_label_config():
    with pytest.raises(ValueError, match="timeout_rule"):
        LabelConfig(timeout_rule="guess")
    with pytest.raises(ValueError, match="horizon"):
        LabelConfig(horizon=0)


class OpenAfterLift:
    """Scripted situation: the expert grasps and lifts; once the puck is 5 cm up, the gripper opens."""

    def __init__(self):
        self.expert, self.released = ScriptedExpert("pick-place"), False

    def reset(self, seed=None):
        self.released = False

    def select_action(self, obs):
        self.released |= obs["privileged"][6] > 0.07
        return np.array([0.0, 0.0, 0.0, -1.0]) if self.released else self.expert.select_action(obs)


def test_drop_detected_in_simulation(make_env):
    env = make_env("pick-place", render=False, max_steps=120)
    traj = run_episode(env, OpenAfterLift(), seed=1)  # a goal high enough not to be reached first
    out, labels = label_trajectory(traj, LabelConfig(), liftable=True)
    assert out.failure_type == FailureType.DROP
    z = traj.signal("object_pos")[:, 2]
    assert z[out.t_f - 1] > 0.05 and z[-1] < 0.03
    assert labels["y"][out.t_f - 30 :].all() and not labels["y"][: out.t_f - 31].any()


class RamTheFixture:
    """Scripted situation: drive the hand down, then at full speed into the button box."""

    def reset(self, seed=None):
        self.t = 0

    def select_action(self, obs):
        self.t += 1
        return np.array([0.0, 1.0, -1.0 if self.t < 20 else 0.0, 1.0])


def test_collision_detected_in_simulation(make_env):
    env = make_env("button-press", render=False, max_steps=80)
    traj = run_episode(env, RamTheFixture(), seed=0)
    out, _ = label_trajectory(traj, LabelConfig(), liftable=False)
    assert out.failure_type == FailureType.COLLISION
    assert 30 < out.t_f < 70
    # The nominal expert on the same layout never crosses the collision threshold.
    expert = run_episode(make_env("button-press", render=False), ScriptedExpert("button-press"), seed=0)
    assert detect_collision(expert, LabelConfig()) is None


def test_counterfactual_point_of_no_return(make_env):
    # Stand still for the whole episode: the expert can still solve the task from early states, not from
    # states too close to the horizon, so t_f lands where the remaining steps no longer suffice.
    class Idle:
        def reset(self, seed=None):
            pass

        def select_action(self, obs):
            return np.zeros(4)

    env = make_env("button-press", render=False, max_steps=120)
    traj = run_episode(env, Idle(), seed=0, keep_snapshots=True)
    replayer = CounterfactualReplayer("button-press", max_steps=120)
    out, _ = label_trajectory(traj, LabelConfig(), liftable=False, replayer=replayer)
    assert out.t_f_rule == "counterfactual" and out.failure_type == FailureType.GRASP_MISALIGNMENT
    assert replayer.succeeds_from(traj.snapshots[out.t_f - 1])
    assert not replayer.succeeds_from(traj.snapshots[out.t_f])
    assert 20 < out.t_f < 120
    replayer.close()
