"""Counterfactual branches (vlashield.evaluation.branches) and the forced gate they engage through."""

import json
import math

import numpy as np
import pytest

from vlashield.cli.main import main
from vlashield.evaluation.branches import (
    BranchConfig,
    branch_points,
    branch_summary,
    read_branches,
    run_branches,
)
from vlashield.shield.gate import ForcedGate

ARMS = ("residual", "resample", "retry", "halt", "handover")
CFG = BranchConfig(split="val", actuators=ARMS, states=2, budget=3, max_episodes=1)
KEYS = ("episode", "step", "arm", "success", "steps_to_outcome", "halted", "policy_calls", "f.p")


def test_forced_gate_is_active_for_exactly_its_steps_and_never_enters_alone():
    gate = ForcedGate()
    assert not gate.active and gate.step(0.99).active is False  # high risk alone never enters
    assert gate.engage(3).event == "enter:forced" and gate.active
    events = [gate.step(0.1) for _ in range(4)]
    assert [e.active for e in events] == [True, True, False, False]
    assert events[2].event == "exit:budget"
    gate.engage(None)
    assert all(gate.step(0.0).active for _ in range(50))
    with pytest.raises(ValueError, match="finite"):
        gate.step(float("nan"))
    with pytest.raises(ValueError, match=">= 1 step"):
        gate.engage(0)


def test_branch_points_are_seeded_distinct_and_inside_the_episode():
    episodes = [
        {"id": f"e{i}", "seed": i, "family": f, "length": n}
        for i, (f, n) in enumerate([("nominal", 50), ("action_noise", 3), ("camera_shift", 1)])
    ]
    cfg = BranchConfig(states=4, families=("nominal", "action_noise"))
    points = branch_points(episodes, cfg)
    assert points == branch_points(episodes, cfg)
    by = {e["id"]: [t for p, t in points if p is e] for e in episodes}
    assert len(by["e0"]) == 4 and len(set(by["e0"])) == 4 and all(1 <= t < 50 for t in by["e0"])
    assert sorted(by["e1"]) == [1, 2] and by["e2"] == []  # as many as the episode has; none from length 1


def test_branch_summary_counts_rescues_and_harms_against_the_bare_branch_of_the_same_state():
    def row(ep, arm, success, family="action_noise"):
        return {"episode": ep, "step": 5, "arm": arm, "success": success, "family": family}

    rows = [row("a", "bare", False), row("a", "retry", True)]  # a rescue
    rows += [row("b", "bare", True), row("b", "retry", False)]  # a harm
    rows += [row("c", "bare", False), row("c", "retry", True)]  # another rescue
    rows += [row("d", "bare", True, "nominal"), row("d", "retry", True, "nominal")]
    rows += [row("e", "retry", True)]  # no bare branch: not counted
    s = branch_summary(rows)["arms"]["retry"]
    assert s["all"]["n"] == 4 and (s["all"]["rescues"], s["all"]["harms"]) == (2, 1)
    assert s["all"]["value"] == pytest.approx(0.25) and s["all"]["rescue_rate"] == 1.0
    assert s["families"]["action_noise"]["value"] == pytest.approx(1 / 3)
    assert s["families"]["nominal"]["harm_rate"] == 0.0


@pytest.fixture(scope="module")
def branched(tmp_path_factory, tiny_run, tiny_policy_dir):
    """Branches of the tiny run's val episode (``vla-shield branch``): every arm, 2 states, in-process."""
    from vlashield.policies.factory import load_policy
    from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig, build_shield, save_shield

    ds, run = tiny_run
    root = tmp_path_factory.mktemp("branches")
    config = ShieldConfig(
        ShieldGateConfig(0.5, 0.2, 1), ActuatorConfig(actuators=("residual",), num_samples=3)
    )
    save_shield(build_shield(run, load_policy(tiny_policy_dir), config), root / "shield", run)
    argv = ["branch", str(ds.path), "--shield", str(root / "shield"), "--out", str(root / "out")]
    argv += ["--actuators", ",".join(ARMS), "--states", "2", "--budget", "3", "--max-episodes", "1"]
    assert main([*argv, "--workers", "0"]) == 0  # the command, as CFG spells it
    return ds, root, json.loads((root / "out" / "branch_summary.json").read_text())


def test_a_bare_branch_reproduces_the_stored_episode_exactly_and_every_arm_is_recorded(branched):
    from vlashield.evaluation.branches import SHARD_SCHEMA
    from vlashield.rollout.store import EpisodeStore

    ds, root, summary = branched
    rows = read_branches(root / "out")
    points = {(r["episode"], r["step"]) for r in rows}
    assert len(points) == 2 and len(rows) == 2 * (1 + len(ARMS))
    shard = EpisodeStore(root / "out" / "shards" / "shard-000", SHARD_SCHEMA, readonly=True)
    episodes = {e["id"]: e for e in ds.episodes}
    for i, r in enumerate(shard.episodes):
        stored = ds.episode_steps(episodes[r["episode"]], "action")
        actions = shard.episode_steps(i, "action")
        assert 1 <= r["step"] < len(stored) and math.isfinite(r["f.p"]) and "f.residual_change" in r
        if r["arm"] == "bare":
            np.testing.assert_array_equal(actions, stored[r["step"] :])  # exactly, not within a tolerance
            assert r["success"] == r["stored_success"] and not shard.episode_steps(i, "acted").any()
        elif r["arm"] == "halt":
            assert r["halted"] and not r["success"] and r["steps_to_outcome"] == 0
        else:
            assert shard.episode_steps(i, "acted")[0]  # engaged from the restore point on
            assert r["steps_to_outcome"] == len(actions)
    calls = {r["arm"]: r["policy_calls"] for r in rows if r["step"] == rows[0]["step"]}
    assert calls["resample"] > calls["bare"]  # 3 candidates per chunk while engaged
    assert set(summary["arms"]) == set(ARMS) and summary["arms"]["halt"]["all"]["arm_sr"] == 0.0
    assert (root / "out" / "branch_summary.md").read_text().startswith("## Counterfactual branches")


def test_a_run_killed_mid_point_resumes_to_the_same_branches_and_another_config_is_refused(
    branched, monkeypatch
):
    from vlashield.rollout.store import EpisodeStore

    ds, root, _ = branched
    append, calls = EpisodeStore.append, []

    def dies_on_the_fourth_branch(self, steps, episode):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt  # stands in for a kill between two commits
        append(self, steps, episode)

    monkeypatch.setattr(EpisodeStore, "append", dies_on_the_fourth_branch)
    with pytest.raises(KeyboardInterrupt):
        run_branches(ds.path, root / "shield", CFG, root / "killed", workers=0)
    assert len(read_branches(root / "killed")) == 3
    monkeypatch.setattr(EpisodeStore, "append", append)
    run_branches(ds.path, root / "shield", CFG, root / "killed", workers=0)

    def table(out):
        return sorted(tuple(r[k] for k in KEYS) for r in read_branches(out))

    assert table(root / "killed") == table(root / "out")
    with pytest.raises(ValueError, match="another shield, dataset or config"):
        run_branches(
            ds.path, root / "shield", BranchConfig(split="val", states=1), root / "killed", workers=0
        )
