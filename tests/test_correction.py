import json

import numpy as np
import pytest

from vlashield.correction import (
    Conceptor,
    CorrectionConfig,
    Corrector,
    PCASubspace,
    conceptor_and,
    conceptor_not,
    conceptor_or,
)
from vlashield.correction.conceptors import choose_aperture
from vlashield.correction.targets import conceptor_targets, target_maps


def _projector(*columns: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(np.stack(columns, axis=1))
    return q @ q.T


def _soft(rng: np.random.Generator, d: int = 6) -> np.ndarray:
    """A random conceptor with eigenvalues strictly inside (0, 1)."""
    return Conceptor(aperture=1.5).fit(rng.normal(size=(200, d)) * rng.uniform(0.2, 2.0, d)).C_


def test_conceptor_is_r_over_r_plus_aperture_squared_inverse():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4)) * np.array([3.0, 1.0, 0.5, 0.1])
    c = Conceptor(aperture=2.0).fit(x)
    r = x.T @ x / len(x)
    np.testing.assert_allclose(c.C_, r @ np.linalg.inv(r + np.eye(4) / 4.0), atol=1e-10)
    assert np.all((c.eigenvalues_ >= 0) & (c.eigenvalues_ < 1)) and 0 < c.quota_ < 1
    np.testing.assert_allclose(c.apply(x[:3]), x[:3] @ c.C_)
    with pytest.raises(ValueError, match="NaN"):
        Conceptor().fit(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="width 3, the conceptor 4"):
        c.apply(np.zeros((2, 3)))


def test_boolean_identities_on_soft_conceptors():
    rng = np.random.default_rng(1)
    c, b = _soft(rng), _soft(rng)
    eye = np.eye(len(c))
    # AND in closed form where both are invertible; AND and OR commute
    np.testing.assert_allclose(
        conceptor_and(c, b), np.linalg.inv(np.linalg.inv(c) + np.linalg.inv(b) - eye), atol=1e-8
    )
    np.testing.assert_allclose(conceptor_and(c, b), conceptor_and(b, c), atol=1e-9)
    np.testing.assert_allclose(conceptor_or(c, b), conceptor_or(b, c), atol=1e-9)
    # De Morgan, both ways
    np.testing.assert_allclose(
        conceptor_not(conceptor_and(c, b)), conceptor_or(conceptor_not(c), conceptor_not(b)), atol=1e-8
    )
    np.testing.assert_allclose(
        conceptor_not(conceptor_or(c, b)), conceptor_and(conceptor_not(c), conceptor_not(b)), atol=1e-8
    )
    # Jaeger's Prop.: C(R) OR C(Q) = C(R + Q) at one aperture
    x1, x2 = rng.normal(size=(300, 5)), rng.normal(size=(300, 5)) * np.arange(1, 6)
    r1, r2 = x1.T @ x1 / 300, x2.T @ x2 / 300
    a = 1.3
    both = (r1 + r2) @ np.linalg.inv(r1 + r2 + np.eye(5) / a**2)
    np.testing.assert_allclose(
        conceptor_or(Conceptor(a).fit(x1).C_, Conceptor(a).fit(x2).C_), both, atol=1e-8
    )


def test_boolean_identities_on_projectors():
    e = np.eye(5)
    p, q = _projector(e[0], e[1]), _projector(e[2])
    np.testing.assert_allclose(conceptor_and(p, p), p, atol=1e-9)  # idempotence
    np.testing.assert_allclose(conceptor_or(p, p), p, atol=1e-9)
    np.testing.assert_allclose(conceptor_and(p, conceptor_not(p)), 0, atol=1e-9)  # C AND NOT C = 0
    np.testing.assert_allclose(conceptor_or(p, q), p + q, atol=1e-9)  # orthogonal ranges add
    np.testing.assert_allclose(conceptor_and(p, q), 0, atol=1e-9)
    tilted = _projector(e[0] + e[2], e[1])  # shares only e[1] with p
    np.testing.assert_allclose(conceptor_and(p, tilted), _projector(e[1]), atol=1e-9)
    with pytest.raises(ValueError, match="square and of one size"):
        conceptor_and(p, np.eye(4))


def test_aperture_rule_finds_the_steepest_growth():
    # isotropic states of variance v: |C|^2 = d (u / (u + 1))^2 with u = v a^2 grows fastest at u = 2
    x = np.random.default_rng(2).normal(size=(20_000, 3)) * 2.0
    assert choose_aperture(x) == pytest.approx(np.sqrt(2 / 4.0), rel=0.15)


def test_pca_subspace_round_trip():
    rng = np.random.default_rng(3)
    h = rng.normal(size=(400, 3)) @ rng.normal(size=(3, 10)) + 5.0  # rank 3 around a mean
    sub = PCASubspace(3).fit(h)
    np.testing.assert_allclose(sub.basis_.T @ sub.basis_, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(sub.reconstruct(h), h, atol=1e-8)
    assert sub.explained_variance_ratio_.sum() == pytest.approx(1.0)
    a = rng.normal(size=(7, 3))
    np.testing.assert_allclose(sub.project(sub.mean_ + sub.lift(a)), a, atol=1e-10)
    with pytest.raises(ValueError, match=r"must be \(N, 10\)"):
        sub.project(np.zeros((2, 9)))
    with pytest.raises(ValueError, match="as many steps and dims"):
        PCASubspace(48).fit(h[:20])


def test_target_moves_a_failure_state_out_of_the_failure_region_only():
    e = np.eye(4)
    conceptors = {"success": _projector(e[0]), "recovery": _projector(e[1]), "type.drop": _projector(e[2])}
    maps = target_maps(conceptors, ["drop"])
    a = np.array([[1.0, 0.5, 2.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    t = conceptor_targets(a, np.array(["drop", "drop"]), maps)
    np.testing.assert_allclose(t[0], [0.0, 0.0, -2.0, 0.0], atol=1e-9)  # the drop direction removed
    np.testing.assert_allclose(t[1], 0.0, atol=1e-9)  # already a success state: no correction
    with pytest.raises(KeyError, match=r"type\.stall"):
        target_maps(conceptors, ["stall"])


def _corrector(width: int = 10, k: int = 3) -> Corrector:
    h = np.random.default_rng(4).normal(size=(100, width))
    sub = PCASubspace(k).fit(h)
    c = Conceptor(2.0).fit(sub.project(h)).C_
    return Corrector(CorrectionConfig(n_components=k), "expert.layer.4", "abc", sub, 2.0, {"success": c})


def test_corrector_round_trips_and_refuses_another_policy_site_or_width(tmp_path):
    corrector = _corrector()
    corrector.save_pretrained(tmp_path)
    loaded = Corrector.from_pretrained(tmp_path, policy_fingerprint="abc", sites={"expert.layer.4": 10})
    np.testing.assert_array_equal(loaded.subspace.basis_, corrector.subspace.basis_)
    np.testing.assert_array_equal(loaded.conceptors["success"], corrector.conceptors["success"])
    assert loaded.site == "expert.layer.4" and loaded.width == 10 and loaded.aperture == 2.0
    with pytest.raises(ValueError, match="corrector for policy abc, not for this policy"):
        Corrector.from_pretrained(tmp_path, policy_fingerprint="other")
    with pytest.raises(ValueError, match="which this policy does not have"):
        Corrector.from_pretrained(tmp_path, sites={"expert.layer.5": 10})
    with pytest.raises(ValueError, match=r"at width 10; this policy.s expert\.layer\.4 is 12 wide"):
        Corrector.from_pretrained(tmp_path, sites={"expert.layer.4": 12})
    weights = tmp_path / "corrector.safetensors"
    weights.write_bytes(weights.read_bytes()[:50])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        Corrector.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="holds no corrector"):
        Corrector.from_pretrained(tmp_path / "nothing")


def test_fit_subspace_reads_training_episodes_only(tmp_path, monkeypatch):
    from vlashield.correction.phase2 import run_fit_subspace
    from vlashield.risk.data import load_split
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data", n_episodes=40)
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="run `vla-shield probe`"):
        run_fit_subspace(ds, run)
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"injection_site": {"site": "expert.layer.5"}}))
    cfg = CorrectionConfig(n_components=4)
    m = run_fit_subspace(ds, run, cfg)["subspace"]
    assert m["site"] == "expert.layer.5" and 0 < m["explained_variance"] <= 1
    assert "recovery" in m["skipped"] and set(m["quota"]) >= {"success", "failure", "type.drop", "type.stall"}
    assert all(0 < q < 1 for q in m["quota"].values())
    assert (run / "figure4_conceptor_quota.png").stat().st_size > 1000
    corrector = Corrector.from_pretrained(run / "corrector", policy_fingerprint="synthetic00000000")
    assert corrector.subspace.basis_.shape == (12, 4)
    from vlashield.correction import phase2

    read = []
    monkeypatch.setattr(phase2, "load_split", lambda d, split: read.append(split) or load_split(d, split))
    assert run_fit_subspace(ds, run, cfg)["subspace"] == m and read == ["train"]
    with pytest.raises(ValueError, match=r"no activations of .vision\.out."):
        run_fit_subspace(ds, run, CorrectionConfig(site="vision.out"))


def test_potent_basis_recovers_the_directions_that_reach_the_action():
    from vlashield.correction.potent import potent_basis, variance_fraction

    rng = np.random.default_rng(5)
    reach, _ = np.linalg.qr(rng.normal(size=(10, 3)))  # only these 3 of 10 directions move the action
    jacobians = [rng.normal(size=(8, 3)) @ reach.T for _ in range(20)]
    basis, eigenvalues = potent_basis(jacobians, energy=0.999)
    assert basis.shape == (10, 3) and np.all(eigenvalues[3:] < 1e-10)
    np.testing.assert_allclose(basis @ basis.T, reach @ reach.T, atol=1e-8)
    cov = np.diag(np.r_[np.ones(3), np.zeros(7)])  # variance only along e0..e2
    assert variance_fraction(np.eye(10)[:, :3], cov) == pytest.approx(1.0)
    assert variance_fraction(np.eye(10)[:, 3:], cov) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="one width"):
        potent_basis([np.zeros((8, 10)), np.zeros((8, 9))])


@pytest.mark.slow
def test_potent_split_on_a_policy_and_its_corrector(tmp_path, tiny_policy_dir):
    from vlashield.correction.phase2 import held_out_episodes, run_fit_subspace, run_potent
    from vlashield.correction.potent import JacobianRecorder
    from vlashield.envs.perturbations import PerturbedEnv, make_variant
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.collect import CollectConfig, collect
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.rollout.episode import observed_env, run_episode

    policy = load_policy(tiny_policy_dir)
    # the recorder acts exactly as the bare policy does
    env = PerturbedEnv(observed_env("push", policy), make_variant("nominal", task="push"))
    bare = run_episode(env, policy, 7).actions[:12]
    recorder = JacobianRecorder(policy, "expert.layer.5", every=2)
    recorded = run_episode(env, recorder, 7).actions[:12]
    np.testing.assert_array_equal(bare, recorded)
    chunk = policy.config.chunk_size * policy.config.action_dim
    assert len(recorder.jacobians) > 0 and recorder.jacobians[0].shape == (chunk, 32)

    cfg = CollectConfig(
        policy=tiny_policy_dir, tasks=("push",), variants={"nominal": 2, "action_noise/continuous": 2}
    )
    collect(cfg, tmp_path / "data", workers=0)
    ds = RolloutDataset(tmp_path / "data")
    ds.split((0.5, 0.25, 0.25))
    assert len(held_out_episodes(ds, 1)) == 1
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"injection_site": {"site": "expert.layer.5"}}))
    run_fit_subspace(ds, run, CorrectionConfig(n_components=4))
    m = run_potent(ds, run, policy, per_task=1)["potent"]
    assert 1 <= m["rank"] <= 32 and 0 < m["variance_fraction_site"] <= 1 + 1e-9
    corrector = Corrector.from_pretrained(run / "corrector")
    assert corrector.potent_basis.shape == (32, m["rank"])
    other = load_policy(tiny_policy_dir)
    next(other.model.parameters()).data += 1.0  # another policy
    with pytest.raises(ValueError, match="another policy"):
        run_potent(ds, run, other)


def test_flow_sampling_is_deterministic_given_a_seed_and_learns_a_conditional_target():
    import torch

    from vlashield.correction.modeling_correction import ResidualFlow

    torch.manual_seed(0)
    cond = torch.randn(512, 3)
    target = cond @ torch.tensor([[1.0, 0.0], [0.0, 2.0], [0.5, -1.0]])  # x1 = A c
    flow = ResidualFlow(2, 3, hidden=64, layers=2, noise_scale=0.0)
    opt = torch.optim.Adam(flow.parameters(), lr=3e-3)
    with torch.no_grad():
        first = float(flow.loss(target, cond, torch.Generator().manual_seed(1)))
    for _ in range(600):
        loss = flow.loss(target, cond)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        assert float(flow.loss(target, cond, torch.Generator().manual_seed(1))) < 0.05 * first
    x = flow.sample(cond[:64], torch.Generator().manual_seed(3), steps=8, method="midpoint")
    assert float(((x - target[:64]) ** 2).mean()) < 0.05 * float((target**2).mean())
    noisy = ResidualFlow(2, 3, noise_scale=1.0)
    a = noisy.sample(cond[:5], torch.Generator().manual_seed(9))
    b = noisy.sample(cond[:5], torch.Generator().manual_seed(9))
    assert torch.equal(a, b) and not torch.equal(a, noisy.sample(cond[:5], torch.Generator().manual_seed(10)))
    with pytest.raises(ValueError, match=r"cond must be \(B, 3\)"):
        flow.sample(torch.zeros(2, 4), torch.Generator())
    with pytest.raises(ValueError, match="NaN"):
        flow.loss(target[:1], torch.full((1, 3), float("nan")))


def test_lifted_residual_is_bounded_and_lifts_to_the_site_width():
    corrector = _corrector(width=10, k=3)
    a = np.array([[30.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    delta = corrector.residual(a, max_norm=2.0)
    assert delta.shape == (2, 10)
    norms = np.linalg.norm(delta, axis=1)
    assert norms[0] == pytest.approx(2.0) and norms[1] == pytest.approx(0.01)  # only the long one is cut
    with pytest.raises(ValueError, match="run `vla-shield potent` first"):
        corrector.residual(a, 2.0, potent_only=True)
    corrector.potent_basis = np.eye(10)[:, :2]  # the action reads the first two coordinates only
    restricted = corrector.residual(a, max_norm=100.0, potent_only=True)
    np.testing.assert_allclose(restricted[:, 2:], 0.0, atol=1e-12)
    np.testing.assert_allclose(restricted[:, :2], corrector.subspace.lift(a)[:, :2])


def test_train_flow_stage_writes_every_role_and_loads_back(tmp_path):
    from vlashield.correction.phase2 import run_fit_subspace, run_train_flow
    from vlashield.correction.training import ROLES, FlowConfig, load_flow
    from vlashield.risk.model import RiskHeadConfig
    from vlashield.risk.phase1 import run_train
    from vlashield.risk.training import RiskTrainConfig
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data", n_episodes=40)
    run = tmp_path / "run"
    head_cfg = RiskTrainConfig(head=RiskHeadConfig(window=4, channels=16, z_dim=16, heads=2), max_epochs=2)
    run_train(ds, run, head_cfg)
    (run / "metrics.json").write_text(json.dumps({"injection_site": {"site": "expert.layer.5"}}))
    run_fit_subspace(ds, run, CorrectionConfig(n_components=4))
    m = run_train_flow(ds, run, FlowConfig(hidden=32, layers=2, max_epochs=3))["flows"]
    assert set(m) == set(ROLES)
    for role in ROLES:
        figures = m[role]
        assert figures["residual_norm"] <= figures["max_norm"] + 1e-9 and 0 <= figures["nonzero_frac"] <= 1
        conditioner, flow, meta = load_flow(run / "corrector", role)
        assert conditioner.role == role
        assert meta["site"] == "expert.layer.5" and flow.dim == 4
    weights = run / "corrector" / "flow_gaussian.safetensors"
    weights.write_bytes(weights.read_bytes()[:64])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_flow(run / "corrector", "gaussian")


def test_rescue_points_and_summary():
    from vlashield.correction.rescue import RescueConfig, rescue_points, rescue_summary
    from vlashield.risk.gate import GateConfig

    episodes = [
        {"id": "a", "success": False, "family": "action_noise", "t_f": 50, "length": 200},
        {"id": "b", "success": False, "family": "image_blur", "t_f": 50, "length": 200},  # not restored
        {"id": "c", "success": False, "family": "joint_noise", "t_f": 10, "length": 200},
        {"id": "d", "success": True, "family": "image_blur", "t_f": -1, "length": 80},
    ]
    risk = [np.r_[np.zeros(30), np.ones(170)]] * 3 + [np.zeros(80)]
    points = rescue_points(episodes, risk, GateConfig(0.9, 0.5, 1), 30, RescueConfig())
    got = [(p["episode"]["id"], p["point"], p["step"]) for p in points]
    # a alarms at 30 <= t_f; c alarms at 30 > t_f = 10 (too late: no first-alarm point); d at random
    assert got[:3] == [("a", "first_alarm", 30), ("a", "t_f-H", 20), ("c", "t_f-H", 0)]
    assert got[3][:2] == ("d", "random") and 0 <= got[3][2] < 80
    rows = [
        {
            "bare_success": False,
            "conceptor": True,
            "expert": True,
            "failure_type": "drop",
            "family": "x",
            "point": "p",
        },
        {
            "bare_success": False,
            "conceptor": False,
            "expert": True,
            "failure_type": "stall",
            "family": "x",
            "point": "p",
        },
        {
            "bare_success": True,
            "conceptor": False,
            "expert": True,
            "failure_type": "none",
            "family": "y",
            "point": "r",
        },
    ]
    s = rescue_summary(rows, ("conceptor",))
    assert s["conceptor"]["rescue"]["rate"] == 0.5 and s["conceptor"]["harm"]["rate"] == 1.0
    assert (
        s["expert"]["rescue"]["rate"] == 1.0
        and s["conceptor"]["rescue_by_failure_type"]["drop"]["rate"] == 1.0
    )


def test_arms_are_compared_by_episode_as_well_as_by_point():
    """Eight points of two episodes that only the residual rescues: by point p = 2 / 2^8, by episode only
    two episodes, p = 0.5; an episode where both rescue the same number of points is a tie."""
    from vlashield.correction.rescues import rescue_summary

    failed = [{"episode": e, "residual": True, "random": False, "expert": True, "family": "f"}
              for e in ("e0", "e1") for _ in range(4)]  # fmt: skip
    failed += [{"episode": "e2", "residual": r, "random": not r, "expert": True, "family": "f"}
               for r in (False, True)]  # fmt: skip
    s = rescue_summary(failed, [], ("residual", "random"), ("family",), controls=("random",))
    test = s["mcnemar"]["residual vs random"]
    assert (test["a_only"], test["b_only"]) == (9, 1) and test["p"] < 0.03
    assert test["episodes"] == {"a_more": 2, "b_more": 0, "n": 3, "p": 0.5}
    assert set(s["mcnemar"]) == {"residual vs random"}  # the control is compared with nothing


@pytest.mark.slow
def test_rescue_test_replays_stored_episodes_and_branches_every_role(tmp_path, tiny_run, tiny_policy_dir):
    """End to end on a random tiny policy: it fails everything, so the conceptors are written by hand."""
    import shutil

    from vlashield.correction.phase2 import run_train_flow
    from vlashield.correction.rescue import RescueConfig, run_rescue
    from vlashield.correction.training import FlowConfig
    from vlashield.policies.factory import load_policy

    ds, shared = tiny_run
    run = tmp_path / "run"
    shutil.copytree(shared, run)
    policy = load_policy(tiny_policy_dir)
    m = run_rescue(ds, run, policy, RescueConfig(budget=4, max_failed=1))["rescue"]
    assert m["failed_points"] >= 1 and m["successful_points"] == 0
    flows = json.loads((run / "metrics.json").read_text())["flows"]
    keys = {"rescue_rate", "harm_rate", "val_loss", "residual_norm", "nonzero_frac"}
    assert keys <= set(flows["conceptor"])
    assert "Oracle-trigger rescue test" in (run / "summary.md").read_text()
    rows = json.loads((run / "rescue_rows.json").read_text())["rows"]
    assert all(
        isinstance(r[k], bool) for r in rows for k in ("conceptor", "gaussian", "own_encoder", "expert")
    )
    before = (run / "rescue_rows.json").stat().st_mtime_ns
    run_rescue(ds, run, policy, RescueConfig(budget=4, max_failed=1))  # resumes: nothing left to run
    assert (run / "rescue_rows.json").stat().st_mtime_ns == before
    run_train_flow(ds, run, FlowConfig(hidden=16, layers=1, max_epochs=1, seed=1), roles=("conceptor",))
    run_rescue(ds, run, policy, RescueConfig(budget=4, max_failed=1))  # another flow: measured afresh
    assert (run / "rescue_rows.json").stat().st_mtime_ns != before


def test_fit_subspace_command_and_its_error(tmp_path, capsys):
    from vlashield.cli.main import main
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    write_synthetic_rollouts(tmp_path / "data", n_episodes=40)
    data, run = str(tmp_path / "data"), tmp_path / "run"
    assert main(["fit-subspace", data, "--run", str(run), "--components", "4"]) == 2
    assert "run `vla-shield probe` on this run folder first" in capsys.readouterr().err
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"injection_site": {"site": "expert.layer.1"}}))
    assert main(["fit-subspace", data, "--run", str(run), "--components", "4"]) == 0
    assert "site expert.layer.1: 4 components explain" in capsys.readouterr().out
    assert "## Phase 2" in (run / "summary.md").read_text()
