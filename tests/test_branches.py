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
    assert str(gate.engage(3)) == "enter:forced" and gate.active
    events = [gate.step(0.1) for _ in range(4)]
    assert [e.active for e in events] == [True, True, False, False]
    assert str(events[2]) == "exit:budget"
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


def test_near_failure_points_come_from_the_window_before_t_f_of_failed_episodes_only():
    episodes = [
        {"id": "ok", "seed": 0, "family": "nominal", "length": 80, "success": True, "t_f": -1},
        {"id": "late", "seed": 1, "family": "image_blur", "length": 200, "success": False, "t_f": 150},
        {"id": "early", "seed": 2, "family": "action_noise", "length": 200, "success": False, "t_f": 3},
    ]
    cfg = BranchConfig(states=5, points="near_failure", window=20)
    by = {e["id"]: [t for p, t in branch_points(episodes, cfg) if p is e] for e in episodes}
    assert by["ok"] == [] and len(set(by["late"])) == 5 and all(130 <= t <= 150 for t in by["late"])
    assert sorted(by["early"]) == [1, 2, 3]  # clipped at step 1
    with pytest.raises(ValueError, match="points must be one of"):
        BranchConfig(points="random").validate()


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


@pytest.mark.slow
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


@pytest.mark.slow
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


def _synthetic_table(n, seed):
    """States where the residual helps at high risk (+1 with probability p, where failure is coming),
    retry only harms, and y = failure within H steps follows p."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, n)
    y = rng.uniform(0, 1, n) < p**2
    helps = y & (rng.uniform(0, 1, n) < p)
    harms = ~y & (rng.uniform(0, 1, n) < 0.1)
    return {
        "features": np.stack([p, rng.normal(0, 1, n), np.where(rng.uniform(0, 1, n) < 0.2, np.nan, 1.0)], 1),
        "names": ["p", "noise", "residual_change"],
        "tasks": list(rng.choice(["push", "pick-place"], n)),
        "episodes": [f"e{i}" for i in range(n)],
        "y": y,
        "value": {
            "residual": helps.astype(int) - harms.astype(int),
            "retry": -(rng.uniform(0, 1, n) < 0.3).astype(int),
        },
    }


def test_the_value_gate_keeps_its_false_trigger_budget_on_held_out_branches_and_picks_the_arm_that_helps():
    from vlashield.shield.value_gate import ValueGate, ValueGateConfig

    budget, fit, rates = 0.05, _synthetic_table(600, 0), []
    for seed in range(1, 21):  # a fresh validation and held-out set each time
        gate = ValueGate(ValueGateConfig(actuators=("residual", "retry"), fpr_budget=budget))
        val, held = _synthetic_table(600, 100 + seed), _synthetic_table(600, 200 + seed)
        gate.fit(fit, val).choose_threshold(val)
        best, gain = gate.choices(held["features"], held["tasks"])
        fired = gain > gate.threshold
        rates.append(fired[~held["y"]].mean())
        assert set(best[fired]) == {0}  # only the residual, which is the arm that helps
        assert fired[held["features"][:, 0] > 0.9].mean() > 0.5 > fired[held["features"][:, 0] < 0.5].mean()
    # in expectation over validation draws (the split-conformal guarantee); 20 draws: standard error ~0.004
    assert np.mean(rates) <= budget + 0.005 and min(rates) < budget
    assert gate.decide({"p": 0.99, "noise": 0.0, "residual_change": np.nan}, "push")[0] == "residual"
    assert gate.decide({"p": 0.01, "noise": 0.0, "residual_change": 1.0}, "push")[0] is None
    assert 0.5 < gate.config.min_p < 0.99  # the lowest risk it engaged at on validation


def test_the_value_gate_round_trips_and_refuses_other_features_and_corrupt_files(tmp_path):
    from vlashield.shield.value_gate import ValueGate, ValueGateConfig

    fit = _synthetic_table(300, 0)
    gate = ValueGate(ValueGateConfig(actuators=("residual", "retry"))).fit(fit)
    gate.choose_threshold(_synthetic_table(300, 1))
    gate.save_pretrained(tmp_path / "g")
    back = ValueGate.from_pretrained(tmp_path / "g")
    held = _synthetic_table(50, 2)
    for a, g in gate.gains(held["features"], held["tasks"]).items():
        np.testing.assert_allclose(back.gains(held["features"], held["tasks"])[a], g, rtol=1e-12)
    assert back.threshold == gate.threshold
    with pytest.raises(ValueError, match="not the ones the gate was fit on"):
        back.decide({"p": 0.5}, "push")
    with pytest.raises(ValueError, match=r"\(S, 3\)"):
        back.gains(held["features"][:, :2], held["tasks"])
    (tmp_path / "g" / "value_gate.json").write_text("{trunc")
    with pytest.raises(ValueError, match="no readable value gate"):
        ValueGate.from_pretrained(tmp_path / "g")


def test_branch_table_pairs_each_state_with_its_bare_branch():
    from vlashield.shield.value_gate import branch_table

    def row(ep, step, arm, success):
        return {
            "episode": ep,
            "step": step,
            "arm": arm,
            "success": success,
            "task": "push",
            "y": True,
            "f.p": 0.5,
        }

    rows = [row("a", 3, "bare", False), row("a", 3, "retry", True), row("a", 7, "bare", True)]
    rows += [row("a", 7, "retry", False), row("b", 1, "retry", True)]  # b has no bare branch
    table = branch_table(rows, ["retry"])
    assert table["names"] == ["p"] and table["value"]["retry"].tolist() == [1, -1]
    with pytest.raises(ValueError, match="no state has a bare branch"):
        branch_table(rows, ["resample"])


@pytest.mark.slow
def test_a_value_gated_shield_decides_from_its_features_without_moving_the_policy_and_round_trips(
    branched, tiny_policy_dir
):
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.episode import EpisodeEnvs, run_episode
    from vlashield.shield import ValueGate, ValueGateConfig, load_shield, with_value_gate
    from vlashield.shield.value_gate import branch_table

    _, root, _ = branched
    arms = ("residual", "retry")
    table = branch_table(read_branches(root / "out"), arms)
    rng = np.random.default_rng(0)  # the shield's feature names, values that include rescues
    names, n = table["names"], 60
    table |= {"features": rng.normal(0, 1, (n, len(names))), "tasks": ["push"] * n, "y": np.ones(n, bool)}
    table |= {"episodes": [f"e{i}" for i in range(n)], "bare_success": np.zeros(n, bool)}
    table["value"] = {a: rng.integers(-1, 2, n) for a in arms}
    gate = ValueGate(ValueGateConfig(actuators=arms, budget=3)).fit(table)
    policy = load_policy(tiny_policy_dir)
    envs = EpisodeEnvs(policy)

    def first_40(actor):  # the first 40 control steps of one episode
        counter = iter(range(1, 41))
        return run_episode(
            envs("push", "action_noise/continuous"), actor, 11, stop=lambda: next(counter) >= 40
        )

    bare = first_40(policy)
    assert bare.length == 40

    gate.threshold = 0.99  # asked at every step (its models saw rescues), engages nowhere
    assert gate.can_engage
    never = with_value_gate(root / "shield", gate, root / "never", policy)
    traj = first_40(never)
    np.testing.assert_array_equal(
        traj.actions, bare.actions
    )  # the features' chunks left the policy as it was
    # every step but step 0 (no reading yet) asked the value gate
    assert sum(e.value_gain is not None for e in never.trace) == len(never.trace) - 1
    assert sum(e.policy_calls for e in never.trace) > bare.length / policy.n_action_steps

    gate.threshold = float("-inf")  # engages its best arm as soon as it has a reading
    with_value_gate(root / "shield", gate, root / "always", policy)
    always = load_shield(root / "always", policy)
    assert always.config.value_gate and always.value_gate.threshold == float("-inf")
    assert always.config.actuators.actuators == arms
    first_40(always)
    first = str(always.trace[1].events[0])
    assert first.startswith("enter:value:") and first.split(":")[2] in arms and always.trace[1].acted
    table["value"] = {a: rng.integers(-1, 1, n) for a in arms}  # no rescue anywhere: nothing to ask
    mute = ValueGate(ValueGateConfig(actuators=arms, budget=3)).fit(table)
    mute.threshold = 0.0
    assert not mute.can_engage
    quiet = with_value_gate(root / "shield", mute, root / "mute", policy)
    first_40(quiet)
    assert not any(e.value_gain is not None for e in quiet.trace)  # no features computed
    with pytest.raises(ValueError, match="pass both or neither"):
        from vlashield.shield import Shield

        Shield(policy, always.head, always.config, always.correction)


@pytest.mark.slow
def test_fit_value_gate_learns_from_one_split_chooses_on_another_and_refuses_foreign_branches(
    branched, tmp_path, capsys
):
    ds, root, _ = branched
    argv = ["branch", str(ds.path), "--shield", str(root / "shield"), "--split", "train", "--states", "1"]
    assert (
        main([*argv, "--actuators", "residual,retry", "--budget", "3", "--out", str(tmp_path / "train")]) == 0
    )
    fit = ["fit-value-gate", "--branches", str(tmp_path / "train"), "--shield", str(root / "shield")]
    fit += ["--actuators", "residual,retry", "--policy", ds.manifest["config"]["policy"]]
    assert main([*fit, "--val", str(root / "out"), "--out", str(tmp_path / "gated")]) == 0
    figures = json.loads((tmp_path / "gated" / "value_gate_fit.json").read_text())
    assert figures["val"]["states"] == 2 and figures["fit_states"] == 2
    pooled = [*fit, "--branches", str(tmp_path / "train"), "--val", str(root / "out")]  # the same rows twice
    assert main([*pooled, "--val", str(root / "out"), "--out", str(tmp_path / "pooled")]) == 0
    assert json.loads((tmp_path / "pooled" / "value_gate_fit.json").read_text())["fit_states"] == 2
    from vlashield.evaluation.branches import branch_sets  # one folder each, as the demo passes them
    from vlashield.policies.factory import load_policy
    from vlashield.shield import ValueGateConfig
    from vlashield.shield.artifact import fit_value_shield

    (fit_rows, val_rows), budget = branch_sets([tmp_path / "train", root / "out"], root / "shield")
    _, direct = fit_value_shield(
        fit_rows,
        val_rows,
        budget,
        root / "shield",
        tmp_path / "direct",
        load_policy(ds.manifest["config"]["policy"]),
        ValueGateConfig(actuators=("residual", "retry")),
    )
    assert direct["fit_states"] == 2 and direct["val"]["states"] == 2
    meta = json.loads((tmp_path / "gated" / "shield.json").read_text())
    assert meta["config"]["value_gate"] and meta["config"]["actuators"]["actuators"] == ["residual", "retry"]
    assert (
        main([*fit, "--val", str(tmp_path / "train"), "--out", str(tmp_path / "x")]) == 2
    )  # shared episodes
    other = tmp_path / "other"
    (other).mkdir()
    for f in (root / "shield").rglob("*"):
        if f.is_file():
            (other / f.relative_to(root / "shield")).parent.mkdir(parents=True, exist_ok=True)
            (other / f.relative_to(root / "shield")).write_bytes(f.read_bytes())
    (other / "shield.json").write_text(
        (other / "shield.json").read_text().replace('"alpha": 1.0', '"alpha": 0.5')
    )
    fit[fit.index(str(root / "shield"))] = str(other)
    assert main([*fit, "--val", str(root / "out"), "--out", str(tmp_path / "y")]) == 2
    assert "made with another shield" in capsys.readouterr().err


def _domain_records(n, seed):
    """Records whose vision site carries the domain (upstream steps shifted along one direction) and whose
    expert site is noise: the router must read the vision site to route."""
    rng = np.random.default_rng(seed)
    domain = rng.integers(0, 2, n)
    vision = rng.normal(0, 1, (n, 8)) + 1.5 * domain[:, None] * np.eye(8)[0]
    return {"expert.layer.8": rng.normal(0, 1, (n, 6)), "vision.out": vision}, domain


def test_domain_routing_sends_synthetic_cases_to_the_site_that_can_fix_them(tmp_path):
    from vlashield.shield.routing import DomainRouter, domain_labels, routing_quality

    assert domain_labels(["action_noise", "joint_noise", "image_blur", "camera_shift"]).tolist() == [
        0,
        0,
        1,
        1,
    ]
    with pytest.raises(ValueError, match="no failure domain"):
        domain_labels(["nominal"])
    router = DomainRouter().fit(*_domain_records(400, 0), *_domain_records(200, 1))
    acts, domain = _domain_records(400, 2)
    q = routing_quality(router, acts, domain)
    assert q["accuracy"] > 0.7 and q["auc"] > 0.8
    upstream = {"expert.layer.8": np.zeros(6), "vision.out": 4.0 * np.eye(8)[0]}
    expert = {"expert.layer.8": np.zeros(6), "vision.out": -4.0 * np.eye(8)[0]}
    assert router.route(upstream) == ("vision_upstream", "vision.out")
    assert router.route(expert) == ("action_expert", "expert.layer.8")
    blind = DomainRouter().fit(
        {"expert.layer.8": _domain_records(400, 0)[0]["expert.layer.8"]},
        _domain_records(400, 0)[1],
        {"expert.layer.8": _domain_records(200, 1)[0]["expert.layer.8"]},
        _domain_records(200, 1)[1],
    )
    assert routing_quality(blind, acts, domain)["auc"] < 0.6  # the expert site alone does not know
    router.save_pretrained(tmp_path / "r")
    back = DomainRouter.from_pretrained(tmp_path / "r")
    np.testing.assert_allclose(back.p_upstream(acts), router.p_upstream(acts), rtol=1e-12)
    with pytest.raises(ValueError, match=r"vision.out: records must be \(N, 8\)"):
        back.p_upstream({"expert.layer.8": np.zeros(6), "vision.out": np.zeros(7)})
    with pytest.raises(ValueError, match="NaN"):
        back.p_upstream({"expert.layer.8": np.full(6, np.nan), "vision.out": np.zeros(8)})


def test_fit_router_chooses_a_site_set_that_reads_the_domain_on_validation(tmp_path):
    """On a collection whose failure domain only the vision site carries, fit_router's validation choice
    reads the vision site and routes held-out steps right; told to read the expert site alone, it cannot."""
    from vlashield.risk.data import load_split
    from vlashield.rollout.synthetic import write_synthetic_rollouts
    from vlashield.shield.routing import RouterConfig, fit_router, routing_quality, routing_steps

    ds = write_synthetic_rollouts(
        tmp_path / "d",
        n_episodes=48,
        sites=("expert.layer.8", "vision.out"),
        families=("action_noise", "image_blur", "joint_noise", "camera_shift"),
    )
    router, figures = fit_router(ds)
    assert figures["chosen"] in ("vision", "all") and set(figures["val"]) == {"expert", "vision", "all"}
    assert "vision.out" in router.sites
    test = routing_steps(load_split(ds, "test"), "perturbed_steps")
    assert set(test[1].tolist()) == {0, 1} and routing_quality(router, *test)["auc"] > 0.95
    blind, _ = fit_router(ds, RouterConfig(sites=("expert.layer.8",)))
    assert routing_quality(blind, *test)["auc"] < 0.7
    with pytest.raises(ValueError, match="lacks the route sites"):
        fit_router(
            ds, RouterConfig(routes={"action_expert": "expert.layer.8", "vision_upstream": "vision.x"})
        )
