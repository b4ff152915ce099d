"""The runtime shield: gate mechanisms, streaming risk, actuators, pairing, fail-safe, the shield folder."""

import functools
import json

import numpy as np
import pytest
import torch

from vlashield.risk.gate import GateConfig, HysteresisGate
from vlashield.shield import ActuatorConfig, Mode, ShieldConfig, ShieldGate, ShieldGateConfig, nominal_floor

from .helpers import tiny_vla_config


def run_gate(cfg, risks, **kwargs):
    gate = ShieldGate(cfg)
    return [gate.step(p, **kwargs) for p in risks]


def active(events):
    return [e.active for e in events]


# --------------------------------------------------------------------------------------------- gate
def test_gate_without_mechanisms_is_the_hysteresis_gate():
    rng = np.random.default_rng(0)
    for _ in range(20):
        risks = rng.uniform(size=80)
        cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.4, exit_steps=2)
        plain = HysteresisGate(GateConfig(0.8, 0.4, 2))
        assert active(run_gate(cfg, risks)) == [plain.step(p) for p in risks]


def test_entry_and_exit_events_name_their_reason():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, exit_steps=2)
    events = run_gate(cfg, [0.1, 0.9, 0.5, 0.2, 0.2, 0.1])
    assert [str(e) for e in events] == ["", "enter", "", "", "exit:low", ""]
    assert active(events) == [False, True, True, True, False, False]


def test_trigger_persistence_blocks_single_spikes():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, persistence=3)
    events = run_gate(cfg, [0.9, 0.1, 0.9, 0.9, 0.9, 0.9])
    assert [str(e) for e in events][:5] == [
        "blocked:persistence",
        "",
        "blocked:persistence",
        "blocked:persistence",
        "enter",
    ]


def test_recovery_budget_and_cooldown():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, budget=3, cooldown=2)
    events = run_gate(cfg, [0.9] * 9)
    assert [str(e) for e in events] == [
        "enter",
        "",
        "",
        "exit:budget",
        "blocked:cooldown",
        "blocked:cooldown",
        "enter",
        "",
        "",
    ]


def test_adaptive_stall_exit_leaves_when_risk_does_not_fall():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, stall_steps=3, stall_margin=0.1)
    assert str(run_gate(cfg, [0.85, 0.9, 0.9, 0.9])[-1]) == "exit:stall"
    falling = run_gate(cfg, [0.85, 0.8, 0.7, 0.6, 0.6])
    assert all(e.active for e in falling)


def test_task_conditioned_and_nominal_aware_thresholds():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, task_delta_high={"push": 0.95})
    assert not any(active(run_gate(cfg, [0.9] * 3, task="push")))
    assert all(active(run_gate(cfg, [0.9] * 3, task="reach")))
    floor = nominal_floor([0.5, 0.6, 0.92, 0.7], quantile=1.0)
    assert floor == pytest.approx(0.92)
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, nominal_floor=floor)
    assert not any(active(run_gate(cfg, [0.9] * 3)))
    assert active(run_gate(cfg, [0.95]))[0]
    with pytest.raises(ValueError, match="task_delta_high"):
        ShieldGateConfig(delta_low=0.5, task_delta_high={"push": 0.2}).validate()


def test_temporal_and_candidate_action_gates():
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, min_action_change=0.2)
    assert str(run_gate(cfg, [0.9], action_change=0.1)[0]) == "blocked:action"
    assert str(run_gate(cfg, [0.9], action_change=0.3)[0]) == "enter"
    asked = []
    cfg = ShieldGateConfig(delta_high=0.8, delta_low=0.3, min_candidate_change=0.05)
    gate = ShieldGate(cfg)
    assert str(gate.step(0.5, candidate_change=lambda: asked.append(1) or 1.0)) == ""
    assert not asked  # only asked when an entry hinges on it
    assert str(gate.step(0.9, candidate_change=lambda: 0.01)) == "blocked:candidate"
    assert str(gate.step(0.9, candidate_change=lambda: 0.5)) == "enter"


def test_always_on_gate_and_bad_settings():
    assert all(active(run_gate(ShieldGateConfig(always_on=True), [0.0, 0.1])))
    with pytest.raises(ValueError, match="finite"):
        ShieldGate(ShieldGateConfig()).step(float("nan"))
    with pytest.raises(ValueError, match="delta_low"):
        ShieldGateConfig(delta_high=0.3, delta_low=0.5).validate()
    with pytest.raises(ValueError, match=r"only .* combine"):
        ActuatorConfig(actuators=("residual", "halt")).validate()
    with pytest.raises(ValueError, match="always-on"):
        ShieldConfig(ShieldGateConfig(always_on=True), ActuatorConfig(actuators=("halt",))).validate()


# ----------------------------------------------------------------------------------- stats
# ------------------------------------------------------------------------------ with a policy
@pytest.fixture(scope="module")
def parts(tiny_run, tiny_policy_dir):
    from vlashield.policies.factory import load_policy

    ds, run = tiny_run
    return ds, run, load_policy(tiny_policy_dir)


def make_shield(parts, gate=None, actuators=("residual",), **kwargs):
    from vlashield.shield import build_shield

    _, run, policy = parts
    cfg = ShieldConfig(gate or ShieldGateConfig(), ActuatorConfig(actuators=actuators), **kwargs)
    return build_shield(run, policy, cfg)


def env_for(policy, variant="action_noise/continuous", task="push"):
    from vlashield.rollout.episode import EpisodeEnvs

    return EpisodeEnvs(policy)(task, variant)


def rollout(env, actor, seed=3, steps=24):
    obs, _ = env.reset(seed)
    actor.reset(seed)
    actions = []
    for _ in range(steps):
        action = actor.select_action(obs)
        actions.append(np.asarray(action).copy())
        obs, *_ = env.step(action)
    return np.array(actions)


NEVER = ShieldGateConfig(persistence=10**6)


def assert_paired(base, actions, shield):
    """The shielded run equals the base run up to the first step the shield acted on."""
    acted = [e.acted for e in shield.trace]
    first = acted.index(True) if any(acted) else len(acted)
    np.testing.assert_array_equal(actions[:first], base[:first])
    return first


def test_streaming_risk_equals_batch_risk_on_a_stored_episode(parts):
    from vlashield.risk.data import load_split
    from vlashield.risk.monitor import RiskMonitor
    from vlashield.risk.training import load_risk_head, predict

    ds, run, _ = parts
    head = load_risk_head(run)
    data = load_split(ds, "all")
    fresh = ds.steps("new_chunk", data.episodes).astype(bool)
    batch = predict(head, data)
    monitor, ahead = RiskMonitor(head), RiskMonitor(head, lookahead=4)
    for sl in data.episode_slices()[:2]:
        monitor.reset()
        ahead.reset()
        streamed, served = [], []
        for i in range(sl.start, sl.stop):
            record = {s: data.acts[s][i] for s in head.site_names}
            if i > sl.start:  # a candidate scored at the step matches the reading it would give
                scored = monitor.score({s: v[None] for s, v in record.items()})[0]
                assert scored == pytest.approx(_peek(monitor, record), abs=1e-6)
            streamed.append(monitor.push(record))
            served.append(ahead.push(record, fresh=bool(fresh[i])))  # readings batched per chunk
        assert fresh[sl].sum() < sl.stop - sl.start  # records do repeat within chunks
        for readings in (streamed, served):
            np.testing.assert_allclose([r.p for r in readings], batch["p"][sl], atol=1e-6)
            np.testing.assert_allclose([r.ttf for r in readings], batch["ttf"][sl], rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(np.stack([r.z for r in readings]), batch["z"][sl], atol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        monitor.push({s: np.full(w, np.nan) for s, w in head.config.sites.items()})
    with pytest.raises(ValueError, match="lacks site"):
        monitor.push({})


def _peek(monitor, record):
    """The risk push(record) would read, without changing the monitor."""
    state = monitor.get_state()
    p = monitor.push(record).p
    monitor.set_state(state)
    return p


def test_a_shield_that_never_triggers_reproduces_the_base_run(parts):
    _, _, policy = parts
    env = env_for(policy)
    base = rollout(env, policy)
    shield = make_shield(parts, NEVER)
    np.testing.assert_array_equal(rollout(env, shield), base)
    assert all(e.mode is Mode.BARE for e in shield.trace) and not shield.faults
    assert shield.trace[0].p is not None and shield.trace[0].ttf is not None and shield.trace[0].policy_calls
    assert all(0.0 <= e.policy_ms <= e.ms for e in shield.trace)


def test_alpha_zero_always_on_residual_is_bit_identical(parts):
    from vlashield.shield import build_shield

    _, run, policy = parts
    env = env_for(policy)
    base = rollout(env, policy)
    cfg = ShieldConfig(ShieldGateConfig(always_on=True), ActuatorConfig(actuators=("residual",), alpha=0.0))
    shield = build_shield(run, policy, cfg)
    np.testing.assert_array_equal(rollout(env, shield), base)
    assert all(e.mode is Mode.RECOVERY and e.actuators == ("residual",) for e in shield.trace)
    assert any(e.delta_norm == 0.0 for e in shield.trace)
    cfg.actuators.alpha = 1.0
    moved = rollout(env, build_shield(run, policy, cfg))
    assert np.abs(moved - base).max() > 1e-6


def test_replan_and_resample_spend_and_choose_as_documented(parts):
    on = ShieldGateConfig(always_on=True)
    _, _, policy = parts
    env = env_for(policy)
    replan = make_shield(parts, on, ("replan",))
    rollout(env, replan, steps=8)
    assert all(e.policy_calls == 1 for e in replan.trace)
    resample = make_shield(parts, on, ("resample",))
    resample.config.actuators.num_samples = 3
    rollout(env, resample, steps=8)
    scored = [e for e in resample.trace if e.candidates is not None]
    assert len(scored) == 2  # one new chunk every n_action_steps
    for e in scored:
        assert len(e.candidates) == 3 and e.chosen == int(np.argmin(e.candidates))


def test_retry_halt_and_handover(parts):
    trigger = ShieldGateConfig(delta_high=0.0, delta_low=0.0)  # enters after the first step
    _, _, policy = parts
    env = env_for(policy, "nominal")
    halt = make_shield(parts, trigger, ("halt",))
    actions = rollout(env, halt, steps=5)
    assert assert_paired(rollout(env, policy, steps=5), actions, halt) == 1
    assert halt.halted and np.all(actions[1:, :3] == 0) and halt.trace[0].entered
    handover = make_shield(parts, trigger, ("handover",))
    obs, _ = env.reset(3)
    handover.reset(3)
    handover.select_action(obs)
    from vlashield.policies.scripted import ScriptedExpert

    np.testing.assert_array_equal(handover.select_action(obs), ScriptedExpert("push").select_action(obs))
    base = rollout(env, policy, steps=90)
    at_once = make_shield(parts, trigger, ("retry",))  # a retry whose target is where the hand already is
    assert_paired(base, rollout(env, at_once, steps=90), at_once)
    assert at_once.trace[1].mode is Mode.RETRY
    retry = make_shield(parts, ShieldGateConfig(delta_high=0.0, delta_low=0.0, persistence=12), ("retry",))
    assert_paired(base, rollout(env, retry, steps=90), retry)
    events = [str(ev) for e in retry.trace for ev in e.events]
    assert retry._retries == retry.config.actuators.retry_budget
    assert events.count("exit:retry_done") == 2 and "exit:retry_budget" in events


def test_retry_motion_backs_off_to_the_last_low_risk_state():
    from vlashield.envs.actions import METAWORLD_ACTIONS
    from vlashield.shield.actuators import RetryMotion

    states = [np.array([0.0, 0.6 + 0.01 * t, 0.2, 0.5]) for t in range(10)]
    risks = [0.1] * 4 + [0.9] * 6
    cfg = ActuatorConfig(actuators=("retry",), retry_steps=20)
    motion = RetryMotion.plan(states, risks, 0.3, 1.0, True, cfg, METAWORLD_ACTIONS)
    np.testing.assert_allclose(motion.target, states[3][:3])  # the most recent step below delta_low
    action = motion.action({"state": states[-1]})
    np.testing.assert_allclose(action, [0.0, -1.0, 0.0, -1.0])  # back along y, gripper opened
    hold = RetryMotion.plan(states, risks, 0.3, 0.7, False, cfg, METAWORLD_ACTIONS)
    near = {"state": states[3] + np.array([0, 0.5 * METAWORLD_ACTIONS.metres_per_unit, 0, 0])}
    assert hold.action(near) is None  # within tolerance: the motion is over
    oldest = RetryMotion.plan(states, [0.9] * 10, 0.3, 0.7, False, cfg, METAWORLD_ACTIONS)
    assert oldest.target[1] == pytest.approx(0.6)  # no low-risk step: the oldest of the lookback


def test_faults_fall_back_to_the_unshielded_action_and_are_logged(parts, monkeypatch):
    _, _, policy = parts
    env = env_for(policy)
    base = rollout(env, policy, steps=6)
    shield = make_shield(parts, NEVER)
    calls = {"n": 0}
    push = shield.monitor.push

    def flaky(record, fresh=True):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("monitor broke")
        return push(record, fresh)

    monkeypatch.setattr(shield.monitor, "push", flaky)
    np.testing.assert_array_equal(rollout(env, shield, steps=6), base)  # the loop never saw the error
    assert shield.faults == [{"t": 2, "kind": "RuntimeError", "message": "monitor broke"}]
    assert [e.mode for e in shield.trace][2:] == [Mode.FAULTED] * 4
    # a NaN correction while acting, and a time-budget overrun, likewise; fail-closed halts instead
    on = make_shield(parts, ShieldGateConfig(always_on=True))
    monkeypatch.setattr(on.correction, "delta", lambda *a: torch.full((32,), float("nan")))
    np.testing.assert_array_equal(rollout(env, on, steps=6)[4:], base[4:])
    assert on.faults and on.faults[0]["kind"] == "FloatingPointError"
    slow = make_shield(parts, NEVER, time_budget_ms=1e-6)
    np.testing.assert_array_equal(rollout(env, slow, steps=3), base[:3])
    assert slow.faults[0]["kind"] == "TimeoutError"
    closed = make_shield(parts, NEVER, time_budget_ms=1e-6, fail_closed=True)
    rollout(env, closed, steps=3)
    assert closed.halted and closed.trace[0].mode is Mode.HALTED


def test_halt_and_fail_closed_act_in_the_policy_action_space(parts):
    """A policy with LIBERO's 7-d actions: a halt and a fail-closed fault hold still in 7-d actions, the
    gripper's command (index 6) kept, the rotation (3-5) still."""
    from dataclasses import replace

    from vlashield.envs.actions import LIBERO_ACTIONS
    from vlashield.policies.tinyvla import TinyVLA, TinyVLAPolicy
    from vlashield.risk.training import load_risk_head
    from vlashield.shield import Shield

    _, run, metaworld = parts
    policy = TinyVLAPolicy(TinyVLA(replace(tiny_vla_config(), action_dim=7, action_space="libero")))
    assert policy.action_space == LIBERO_ACTIONS
    obs, _ = env_for(metaworld, "nominal").reset(3)  # the tiny policy reads Meta-World's observation
    trigger = ShieldGateConfig(delta_high=0.0, delta_low=0.0)  # enters after the first step
    halt = Shield(policy, load_risk_head(run), ShieldConfig(trigger, ActuatorConfig(actuators=("halt",))))
    halt.reset(3)
    first, *held = [halt.select_action(obs) for _ in range(4)]
    assert halt.halted and first.shape == (7,)
    for action in held:
        assert action.shape == (7,) and np.all(action[:6] == 0) and action[6] == first[6]
    cfg = ShieldConfig(NEVER, ActuatorConfig(actuators=("halt",)), time_budget_ms=1e-6, fail_closed=True)
    closed = Shield(policy, load_risk_head(run), cfg)
    closed.reset(3)
    actions = [closed.select_action(obs) for _ in range(3)]
    assert closed.faults[0]["kind"] == "TimeoutError" and closed.halted
    assert all(a.shape == (7,) and a[6] == -1.0 and np.all(a[:6] == 0) for a in actions)  # open before any


def test_shield_folder_round_trip_and_refuses_another_policy(parts, tmp_path):
    from vlashield.policies.tinyvla import TinyVLA, TinyVLAPolicy
    from vlashield.shield import load_shield, save_shield

    from .helpers import tiny_vla_config

    _, run, policy = parts
    shield = make_shield(parts, ShieldGateConfig(delta_high=0.6, persistence=2), ("residual", "replan"))
    save_shield(shield, tmp_path / "shield", run)
    loaded = load_shield(tmp_path / "shield", policy)
    assert loaded.config == shield.config
    env = env_for(policy)
    np.testing.assert_array_equal(rollout(env, loaded, steps=10), rollout(env, shield, steps=10))
    torch.manual_seed(1)
    other = TinyVLAPolicy(TinyVLA(tiny_vla_config()))
    with pytest.raises(ValueError, match="is a shield for policy tinyvla"):
        load_shield(tmp_path / "shield", other)
    (tmp_path / "shield" / "shield.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt or not a shield"):
        load_shield(tmp_path / "shield", policy)
    meta = json.loads((run / "risk_head.json").read_text())
    assert meta["config"]["policy_fingerprint"] == policy.fingerprint()


@pytest.mark.slow
def test_make_shield_and_evaluate_commands(parts, tmp_path, tiny_policy_dir, capsys):
    from vlashield.cli.main import main
    from vlashield.config import save_config

    _, run, _ = parts
    cfg = ShieldConfig(
        ShieldGateConfig(delta_high=0.6), ActuatorConfig(actuators=("resample",), num_samples=2)
    )
    save_config(cfg, tmp_path / "shield.yaml")
    common = ["--policy", tiny_policy_dir]
    assert (
        main(
            [
                "make-shield",
                "--run",
                str(run),
                "--config",
                str(tmp_path / "shield.yaml"),
                *common,
                "--out",
                str(tmp_path / "shield"),
            ]
        )
        == 0
    )
    args = [
        "evaluate",
        "--shield",
        str(tmp_path / "shield"),
        *common,
        "--tasks",
        "button-press",
        "--families",
        "nominal",
        "--episodes",
        "1",
        "--workers",
        "0",
        "--out",
        str(tmp_path / "eval"),
    ]
    assert main(args) == 0
    report = json.loads((tmp_path / "eval" / "closed_loop.json").read_text())
    assert [(r["task"], r["perturbation"], r["n"]) for r in report["rows"]] == [
        ("button-press", "nominal", 1),
        ("all", "nominal", 1),
    ]
    assert "| all | nominal | 1 |" in capsys.readouterr().out
    assert main(["evaluate", "--shield", str(tmp_path), *common, "--out", str(tmp_path / "x")]) == 2
    assert "not a shield folder" in capsys.readouterr().err


def _second_site_run(parts, tmp_path, site="expert.layer.3"):
    """A copy of the tiny run whose corrector and conceptor flow sit at ``site`` (the same risk head)."""
    import shutil

    from vlashield.correction.conceptors import Conceptor
    from vlashield.correction.configuration_correction import CorrectionConfig
    from vlashield.correction.corrector import Corrector
    from vlashield.correction.phase2 import run_train_flow
    from vlashield.correction.subspace import PCASubspace
    from vlashield.correction.training import FlowConfig
    from vlashield.risk.data import load_split

    ds, run, policy = parts
    other = tmp_path / "other_run"
    shutil.copytree(run, other)
    shutil.rmtree(other / "corrector")
    sub = PCASubspace(4).fit(load_split(ds, "train").acts[site])
    a = sub.project(load_split(ds, "train").acts[site])
    types = sorted({e["failure_type"] for e in ds.episodes})
    conceptors = {"success": Conceptor(2.0).fit(a[: len(a) // 2]).C_}
    conceptors |= {f"type.{t}": Conceptor(2.0).fit(a[len(a) // 2 :]).C_ for t in types}
    Corrector(
        CorrectionConfig(n_components=4), site, policy.fingerprint(), sub, 2.0, conceptors
    ).save_pretrained(other / "corrector")
    run_train_flow(ds, other, FlowConfig(hidden=16, layers=1, max_epochs=1), roles=("conceptor",))
    return other


def _constant_router(domain: str, routes: dict[str, str], width: int):
    """A router over expert.layer.5 (``width`` wide) that always names ``domain``."""
    from vlashield.shield.routing import DOMAINS, DomainRouter, RouterConfig

    rng = np.random.default_rng(0)
    acts = {"expert.layer.5": rng.normal(size=(40, width))}
    labels = np.arange(40) % 2
    router = DomainRouter(RouterConfig(routes=routes)).fit(acts, labels, acts, labels)
    router._coef = np.zeros_like(router._coef)
    router._intercept = 50.0 if domain == DOMAINS[1] else -50.0
    return router


def test_a_routed_shield_writes_the_routed_domains_correction_at_its_site(parts, tmp_path):
    """Each residual entry asks the router; its domain's correction (and site) is written until the next
    entry, traced; the folder round-trips; a route to a site its correction is not at is refused."""
    from vlashield.shield import load_shield, route_shield, save_shield

    _, run, policy = parts
    width = policy.sites["expert.layer.5"].width
    other = _second_site_run(parts, tmp_path)
    routes = {"action_expert": "expert.layer.5", "vision_upstream": "expert.layer.3"}
    gate = ShieldGateConfig(delta_high=0.0, delta_low=0.0, exit_steps=10**6)  # enters at the first reading
    base = make_shield(parts, gate)
    save_shield(base, tmp_path / "base", run)
    env = env_for(policy)
    runs = {}
    for domain in ("action_expert", "vision_upstream"):
        router = _constant_router(domain, routes, width)
        assert router.widths == {"expert.layer.5": width}
        shield = route_shield(tmp_path / "base", router, other, tmp_path / domain, policy)
        runs[domain] = rollout(env, shield, steps=12)
        entries = [e for e in shield.trace if e.entered]
        assert entries and all(e.domain == domain for e in entries)
        assert shield.correction.site == routes[domain]
        assert any(e.delta_norm is not None for e in shield.trace)
        loaded = load_shield(tmp_path / domain, policy)
        assert loaded.config.routed and loaded.router is not None
        assert {d: c.site for d, c in loaded.corrections.items()} == routes
        np.testing.assert_array_equal(rollout(env, loaded, steps=12), runs[domain])
    np.testing.assert_array_equal(runs["action_expert"], rollout(env, make_shield(parts, gate), steps=12))
    assert not np.array_equal(runs["action_expert"], runs["vision_upstream"])  # another site's residual
    wrong = _constant_router(
        "action_expert", {"action_expert": "expert.layer.8", "vision_upstream": "vision.out"}, width
    )
    with pytest.raises(ValueError, match=r"sends action_expert to expert\.layer\.8"):
        route_shield(tmp_path / "base", wrong, other, tmp_path / "wrong", policy)


@pytest.mark.slow
def test_a_view_shield_turns_a_turned_camera_back_deblurs_and_leaves_a_nominal_run_paired(
    parts, tmp_path, tiny_policy_dir
):
    """``view-shield`` fits on the env's nominal first images; nominal: no camera found turned or blurred,
    actions equal the plain shield's; camera_shift: the wrist camera is found turned at step 0 and every
    step is rectified (the policy sees other images, so it acts otherwise), a time budget is not charged
    with the calibration; image_blur: every camera found blurred by about the true sigma (and not turned);
    evaluate refuses tasks without a reference; a config without its rectifier is refused."""
    from vlashield.cli.main import main
    from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
    from vlashield.rectification.turn import rotation_matrix
    from vlashield.shield import Shield, load_shield, save_shield

    _, run, policy = parts
    base = make_shield(parts, NEVER)
    save_shield(base, tmp_path / "base", run)
    argv = ["view-shield", "--shield", str(tmp_path / "base"), "--tasks", "push", "--policy", tiny_policy_dir]
    assert main([*argv, "--out", str(tmp_path / "view")]) == 0
    viewed = load_shield(tmp_path / "view", policy)
    assert viewed.config.view and viewed.view.tasks == ["push"] and viewed.view.fovy == {"gripperPOV": 90.0}
    nominal = env_for(policy, "nominal")
    np.testing.assert_array_equal(rollout(nominal, viewed, steps=8), rollout(nominal, base, steps=8))
    assert viewed.trace[0].view.found == {} and not any(e.rectified for e in viewed.trace)
    shifted = env_for(policy, "camera_shift/continuous")
    actions = rollout(shifted, viewed, steps=8)
    turn = rotation_matrix(
        torch.tensor(np.radians(viewed.trace[0].view.found["gripperPOV"]["degrees"]), dtype=torch.float32)
    )
    assert np.degrees(np.arccos((torch.trace(turn).item() - 1) / 2)) > 12  # seed 3: a 16.7-degree turn
    assert all(e.rectified for e in viewed.trace) and not viewed.faults
    assert set(viewed.trace[0].view.found) == {"gripperPOV"}  # the orbiting corner camera: neither
    assert not np.array_equal(actions, rollout(shifted, base, steps=8))
    np.testing.assert_array_equal(rollout(shifted, viewed, steps=8), actions)  # reset forgets the turn found
    viewed.config.time_budget_ms = 200.0  # the once-per-episode calibration is not charged to the budget
    np.testing.assert_array_equal(rollout(shifted, viewed, steps=8), actions)
    assert not viewed.faults and viewed.trace[0].view.ms > 0
    rollout(env_for(policy, "image_blur/continuous"), viewed, steps=4)  # every camera blurred, sigma 12 px
    found = viewed.trace[0].view.found
    assert set(found) == set(policy.observation.cameras)
    assert all(
        f["blur"].startswith("gaussian") and abs(float(f["blur"].split()[1]) - 12) <= 1
        for f in found.values()
    )
    assert all(e.rectified for e in viewed.trace) and "degrees" not in found["gripperPOV"]
    rollout(env_for(policy, "brightness/continuous"), viewed, steps=4)  # a dimmer light on every camera
    assert {c: set(f) for c, f in viewed.trace[0].view.found.items()} == {
        c: {"light", "gains"} for c in policy.observation.cameras
    }
    rollout(env_for(policy, "occluder/continuous"), viewed, steps=4)  # outside every model: untouched
    assert viewed.trace[0].view.found == {} and not any(e.rectified for e in viewed.trace)
    # a blur from step 20 on: looked for at chunk steps (--onset-ratio), found at step 20 (a chunk step);
    # the run is the plain shield's until then
    assert main([*argv, "--onset-ratio", "0.05", "--out", str(tmp_path / "onset")]) == 0
    onset = load_shield(tmp_path / "onset", policy)
    late = env_for(policy, "image_blur/onset20")
    actions = rollout(late, onset, steps=28)
    found = [e.t for e in onset.trace if e.view.found]
    assert found == [20] and set(onset.trace[20].view.found) == set(policy.observation.cameras)
    assert all(abs(float(f["blur"].split()[1]) - 12) <= 1.5 for f in onset.trace[20].view.found.values())
    assert not any(e.rectified for e in onset.trace[:20]) and onset.trace[20].rectified
    np.testing.assert_array_equal(actions[:20], rollout(late, base, steps=20))
    obs, _ = late.reset(3)
    onset.reset(3)
    for _ in range(20):
        obs, *_ = late.step(onset.select_action(obs))
    onset.mode = Mode.HALTED  # a halted episode never calls the policy: its images are not looked at
    onset.select_action(obs)
    assert onset.trace[-1].mode is Mode.HALTED and not onset.trace[-1].rectified
    assert onset.trace[-1].view.found is None  # the blur beginning at this step was not looked for
    cfg = ClosedLoopConfig(policy=tiny_policy_dir, tasks=("pick-place",), families=("nominal",), episodes=1)
    with pytest.raises(ValueError, match=r"no reference for tasks \['pick-place'\]"):
        evaluate_shield(tmp_path / "view", cfg, tmp_path / "eval", workers=0)
    assert not (tmp_path / "eval").exists()  # refused before anything was written
    with pytest.raises(ValueError, match=r"config\.view and a ViewRectifier"):
        Shield(policy, base.head, ShieldConfig(NEVER, ActuatorConfig(actuators=("residual",)), view=True),
               base.correction)  # fmt: skip


def test_the_pairing_check_compares_raw_observations_up_to_the_first_different_action():
    from vlashield.evaluation.closed_loop import pairing_error

    o = ["s0:i0", "s1:-", "s2:i2", "s3:-"]  # state:images, "-" where no one read (rendered) the images
    knock = {"seed": 0, "perturbations": [{"name": "camera_knock/step40", "schedule": {"start": 40}}]}
    base = {"observations": o, "actions": ["a0", "a1", "a2", "a3"], "realisation": knock}
    pairing_error = functools.partial(pairing_error, realisation=knock)  # the same perturbation in both arms
    assert pairing_error(base, o, ["a0", "a1", "a2", "a3"], 4) == (-1, None)
    # the actions part at 2, where the shield acted: observations 0-2 must agree, 3 may differ
    assert pairing_error(base, [*o[:3], "x:-"], ["a0", "a1", "b2", "b3"], 2) == (2, None)
    assert "before the shield acted (3)" in pairing_error(base, [*o[:3], "x:-"], ["a0", "a1", "b2"], 3)[1]
    # another realisation (another seed, another blur): other observations before any action differed
    assert "other observations at step 0" in pairing_error(base, ["s0:x", *o[1:]], base["actions"], 0)[1]
    assert "at step 1" in pairing_error(base, ["s0:i0", "x:-", *o[2:]], ["a0", "b1", "b2", "b3"], 0)[1]
    # images read by one arm only (a shield looking between the policy's chunks) are not compared
    assert pairing_error(base, ["s0:i0", "s1:i1", "s2:i2", "s3:i3"], base["actions"], 4) == (-1, None)
    assert pairing_error(base, o[:3], ["a0", "a1", "a2"], 3) == (3, None)  # a halt ended it
    # a rectified pair (its actions part at step 0) whose knock comes at another step: caught, although
    # no observation after step 0 is compared
    later = {"seed": 0, "perturbations": [{"name": "camera_knock/step40", "schedule": {"start": 60}}]}
    error = pairing_error(base, [o[0], "x:x", "y:y", "z:z"], ["b0", "b1", "b2", "b3"], 0, realisation=later)
    assert error[0] == 0 and "perturbations differ" in error[1]


@pytest.mark.slow
def test_a_fault_after_a_gate_entry_counts_as_the_shield_acting_in_the_pairing(
    parts, tmp_path, tiny_policy_dir
):
    """The flow knows push only: on pick-place the residual faults at the first remedy step, after the
    entry flushed the policy's queue; the fail-open steps that follow are the bare policy's, but not its
    base run's (another chunk), so the pairing counts them as the shield acting instead of refusing the
    pair."""
    from vlashield.config import config_to_dict
    from vlashield.evaluation.closed_loop import PairWorker
    from vlashield.rollout.labels import LabelConfig
    from vlashield.shield import save_shield

    _, run, _ = parts
    always = ShieldGateConfig(delta_high=0.0, delta_low=0.0, exit_steps=10**6)
    save_shield(make_shield(parts, always), tmp_path / "always", run)
    worker = PairWorker(
        tiny_policy_dir, str(tmp_path / "always"), config_to_dict(LabelConfig(timeout_rule="stall"))
    )
    pair = worker.run("pick-place", "action_noise/continuous", 3)
    assert (
        pair["faults"] == ["ValueError"] and worker.shield.trace[pair["first_entry"] + 1].mode is Mode.FAULTED
    )
    assert pair["diverged_at"] >= pair["first_entry"]


def test_pairing_fails_on_a_planted_mismatch_rectified_pairs_included(parts, tmp_path, tiny_policy_dir):
    """A blurred pair that the view shield rectifies from step 0 is paired; its base arm made under
    another blur (another realisation of the perturbation) is caught, by the realisation records and by
    the observations at step 0, though the shield changed the policy's input from that step on."""
    from vlashield.cli.main import main
    from vlashield.config import config_to_dict
    from vlashield.evaluation.closed_loop import PairWorker
    from vlashield.rollout.labels import LabelConfig
    from vlashield.shield import save_shield

    _, run, _ = parts
    save_shield(make_shield(parts, NEVER), tmp_path / "base", run)
    argv = ["view-shield", "--shield", str(tmp_path / "base"), "--tasks", "push", "--policy", tiny_policy_dir]
    assert main([*argv, "--out", str(tmp_path / "view")]) == 0
    worker = PairWorker(
        tiny_policy_dir, str(tmp_path / "view"), config_to_dict(LabelConfig(timeout_rule="stall"))
    )
    blur = "image_blur/continuous"
    pair = worker.run("push", blur, 3)
    assert pair["rectified"] and len(pair["base"]["observations"]) == pair["base"]["length"]
    envs = worker.envs
    worker.envs = lambda task, family: envs(task, family, 6.0)  # the base arm under a weaker blur
    planted = worker.base("push", blur, 3)
    worker.envs = envs
    with pytest.raises(RuntimeError, match="the arms' perturbations differ"):  # from the realisations
        worker.run("push", blur, 3, planted)
    # and from the images alone, were the realisation record to agree
    with pytest.raises(RuntimeError, match="other observations at step 0"):
        worker.run("push", blur, 3, planted | {"realisation": pair["base"]["realisation"]})


def test_a_trace_is_read_through_its_typed_records():
    """Whether the shield took a step's action and whether the gate entered at it are the record's own
    answers, from one Mode and typed events, for every mode (no reader matches mode or event strings)."""
    from vlashield.shield import GateEvent, StepRecord

    acted = {mode: StepRecord(0, mode).acted for mode in Mode}
    assert acted == {Mode.BARE: False, Mode.FAULTED: False, Mode.RECOVERY: True, Mode.RETRY: True,
                     Mode.HANDOVER: True, Mode.HALTED: True}  # fmt: skip
    step = StepRecord(3, Mode.RECOVERY, actuators=("resample",))
    step.note(GateEvent(False))  # nothing happened: not kept
    step.note(GateEvent(False, "blocked", "cooldown"))
    assert not step.entered and [str(e) for e in step.events] == ["blocked:cooldown"]
    step.note(GateEvent(True, "enter", "value:resample"))
    assert step.entered and step.events[-1].reason == "value:resample"
    assert not StepRecord(4).rectified and StepRecord(4).view.found is None
