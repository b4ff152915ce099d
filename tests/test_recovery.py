"""Recovery data, corrections trained on it through the frozen policy, and their rescue test."""

import json
import shutil

import numpy as np
import pytest
import torch

from vlashield.recovery.data import RecoveryConfig, recovery_points


def _episode(i, success, t_f, length, family="action_noise"):
    return {"id": f"e{i}", "success": success, "t_f": t_f, "length": length, "family": family}


def test_recovery_points_lie_on_chunk_boundaries_in_the_failing_window():
    cfg = RecoveryConfig(every=4, horizons=2, safe_points=3, families=("action_noise",))
    episodes = [
        _episode(0, False, 90, 150),
        _episode(1, False, 20, 150),  # the window is cut at step 0
        _episode(2, False, 90, 150, family="image_blur"),  # not a family of the config: no point
        _episode(3, True, -1, 70, family="image_blur"),  # successful episodes of any family
    ]
    points = recovery_points(episodes, horizon=30, n_action_steps=4, cfg=cfg)

    def by(i, kind):
        return [p["step"] for p in points if p["episode"]["id"] == f"e{i}" and p["kind"] == kind]

    assert by(0, "failing") == list(range(28, 89, 4))  # [90 - 60, 90] on multiples of 4, t_f itself at 88
    assert by(1, "failing") == list(range(0, 21, 4))
    assert by(2, "failing") == [] and by(2, "safe") == []
    assert 1 <= len(by(3, "safe")) <= 3 and all(t % 4 == 0 and 0 <= t < 70 for t in by(3, "safe"))
    assert recovery_points(episodes, 30, 4, cfg) == points  # seeded


def _tiny_policy_at_push(tiny_policy_dir, make_env, seed):
    """The tiny policy reset to ``seed`` and the first observation of push at that seed."""
    from vlashield.policies.factory import load_policy

    policy = load_policy(tiny_policy_dir)
    env = make_env("push", image_size=policy.observation.image_size, cameras=policy.observation.cameras)
    obs, _ = env.reset(seed)
    policy.reset(seed)
    return policy, obs


def test_the_chunk_decoder_computes_the_chunk_the_policy_acts_on_with_and_without_a_delta(
    tiny_policy_dir, make_env
):
    policy, obs = _tiny_policy_at_push(tiny_policy_dir, make_env, 3)
    site = "expert.layer.2"
    delta = torch.randn(policy.sites[site].width) * 0.5
    for d in (None, delta):
        if d is None:
            acted = policy.predict_action_chunk(obs)[0]
        else:
            with policy.write(site, d):
                acted = policy.predict_action_chunk(obs)[0]
        enc = policy.encode(obs)
        with torch.no_grad():
            if d is None:
                decoded = policy.decoder.decode(enc, policy.noise())[0]
            else:
                with policy.write(site, d[None]):
                    decoded = policy.decoder.decode(enc, policy.noise())[0]
        np.testing.assert_allclose(decoded.double().numpy(), acted, atol=1e-6)
    assert not np.allclose(acted, policy.predict_action_chunk(obs)[0])  # the delta moved the chunk


@pytest.fixture(scope="module")
def recovery(tmp_path_factory, tiny_run, tiny_policy_dir):
    """Recovery points of the tiny run's collection (every split; the tiny policy fails every episode)."""
    from vlashield.policies.factory import load_policy
    from vlashield.recovery.data import collect_recovery

    ds, _ = tiny_run
    out = tmp_path_factory.mktemp("recovery") / "points"
    policy = load_policy(tiny_policy_dir)
    cfg = RecoveryConfig(
        sites=("expert.layer.2", "expert.layer.5"), every=24, splits=("train", "val", "test")
    )
    summary = collect_recovery(ds, policy, out, cfg)
    return ds, policy, out, cfg, summary


@pytest.mark.slow
def _recoverable(out):
    """The tiny run's recovery points with every point called recoverable (its expert rescues nothing)."""
    from vlashield.recovery.data import RecoveryData

    data = RecoveryData(out)
    for row in data.rows:
        row["expert_success"] = True
    return data


def test_recovery_data_records_the_policy_and_the_expert_at_the_replayed_state(recovery):
    from vlashield.policies.scripted import ScriptedExpert
    from vlashield.recovery.data import RecoveryData, collect_recovery
    from vlashield.rollout.episode import EpisodeEnvs
    from vlashield.rollout.replay import replay_stored

    ds, policy, out, cfg, summary = recovery
    data = RecoveryData(out)
    n = len(data.rows)
    assert n >= 4 and all(r["kind"] == "failing" for r in data.rows)  # every tiny episode failed
    assert sum(s["failing"] for s in summary.values()) == n
    assert data.arrays["images"].shape == (n, 2, *[policy.observation.image_size] * 2, 3)
    assert data.arrays["site.expert.layer.5"].shape == (n, policy.sites["expert.layer.5"].width)
    assert all(isinstance(r["expert_success"], bool) for r in data.rows)
    # a point replayed afresh: the policy's chunk there is the stored own chunk, the expert's first action
    # from that state the stored expert chunk's first action, and the observation the stored one
    i = len(data.rows) - 1
    row = data.rows[i]
    e = next(e for e in ds.episodes if e["id"] == row["episode"])
    env = EpisodeEnvs(policy)(e["task"], e["variant"])
    policy.reset(int(e["seed"]))
    obs = replay_stored(env, policy.select_action, e, ds.episode_steps(e, "action"), row["step"])
    np.testing.assert_array_equal(obs["images"]["corner"], data.arrays["images"][i, 0])
    np.testing.assert_allclose(policy.predict_action_chunk(obs)[0], data.arrays["own_chunk"][i], atol=1e-6)
    first = np.clip(ScriptedExpert(e["task"]).select_action(obs), -1, 1)
    np.testing.assert_allclose(first, data.arrays["expert_chunk"][i, 0], atol=1e-6)
    before = (out / "episodes.parquet").stat().st_mtime_ns
    collect_recovery(ds, policy, out, cfg)  # resumes: every point is there
    assert (out / "episodes.parquet").stat().st_mtime_ns == before


@pytest.mark.slow
def test_a_residual_trained_through_the_policy_moves_its_chunk_towards_the_expert(recovery, tmp_path):
    from vlashield.recovery.corrections import BehaviourConfig, RecoveryCorrection, train_correction

    _, policy, out, _, _ = recovery
    data = _recoverable(out)
    cams = policy.observation.cameras
    for kind in ("residual", "action_head"):
        bcfg = BehaviourConfig(kind=kind, site="expert.layer.5", n_components=4, hidden=32, max_epochs=30,
                               patience=30, lr=3e-3)  # fmt: skip
        model, figures = train_correction(data, policy, bcfg)
        assert figures["train_points"] >= 1 and figures["val_points"] >= 1
        model.save_pretrained(tmp_path)
        loaded = RecoveryCorrection.from_pretrained(tmp_path, kind, policy)
        # at a training point, acting with the loaded correction (the run-time path) is closer to the
        # expert's executed actions than the policy's own chunk
        i = int(data.select("train")[0])
        obs = data.observation(i, cams)
        policy.reset(int(data.rows[i]["seed"]))
        policy.set_state(data.policy_state(i))
        chunk, norm = loaded.chunk(policy, obs, data.rows[i]["task"])
        expert, k = data.arrays["expert_chunk"][i], policy.n_action_steps
        corrected, own = (
            float(np.sum((c[:k] - expert[:k]) ** 2)) for c in (chunk, data.arrays["own_chunk"][i])
        )
        assert corrected < 0.95 * own, kind
        assert (norm > 0) == (kind == "residual") and norm <= model.max_norm + 1e-5
    with pytest.raises(ValueError, match="another policy"):
        other = type("P", (), {"fingerprint": lambda self: "0" * 16, "sites": policy.sites})()
        RecoveryCorrection.from_pretrained(tmp_path, "residual", other)


@pytest.mark.slow
def test_the_rescue_test_branches_every_arm_and_resumes(recovery, tmp_path):
    from vlashield.recovery.corrections import BehaviourConfig, RecoveryCorrection, train_correction
    from vlashield.recovery.data import RecoveryData
    from vlashield.recovery.rescue import recovery_rescue

    ds, policy, out, _, _ = recovery
    data = _recoverable(out)
    bcfg = BehaviourConfig(site="expert.layer.5", n_components=4, hidden=16, max_epochs=2)
    model, _ = train_correction(data, policy, bcfg)
    model.save_pretrained(tmp_path / "c")
    corrections = {"residual": RecoveryCorrection.from_pretrained(tmp_path / "c", "residual", policy)}
    test = RecoveryData(out)
    rows_path = tmp_path / "rows.json"
    summary = recovery_rescue(test, ds, policy, corrections, rows_path, budget=4)
    rows = json.loads(rows_path.read_text())["rows"]
    assert len(rows) == len(test.rows) == summary["failing_points"]
    assert all(isinstance(r[arm], bool) for r in rows for arm in ("residual", "random"))
    assert {"residual vs random"} <= set(summary["mcnemar"])
    before = rows_path.stat().st_mtime_ns
    recovery_rescue(test, ds, policy, corrections, rows_path, budget=4)  # resumes: nothing left
    assert rows_path.stat().st_mtime_ns == before
    shutil.rmtree(tmp_path / "c")


@pytest.mark.slow
def test_the_recovery_data_command_and_its_error(tiny_run, tiny_policy_dir, tmp_path, capsys):
    from vlashield.cli.main import main

    ds, _ = tiny_run
    args = ["recovery-data", str(ds.path), "--out", str(tmp_path / "r"), "--policy", tiny_policy_dir]
    assert main([*args, "--splits", "test", "--every", "40"]) == 0
    assert "test: " in capsys.readouterr().out and (tmp_path / "r" / "episodes.parquet").exists()
    assert main([*args[:-2], "--out", str(tmp_path / "s"), "--splits", "holdout"]) == 2
    assert "unknown splits ['holdout']" in capsys.readouterr().err


def test_a_potent_restricted_subspace_lies_in_its_span_and_reach_is_measured_to_first_order():
    from vlashield.correction.potent import reachable_share
    from vlashield.correction.subspace import PCASubspace

    rng = np.random.default_rng(0)
    h = rng.normal(size=(200, 10)) * np.arange(1, 11)
    within = np.linalg.qr(rng.normal(size=(10, 4)))[0]
    sub = PCASubspace(3).fit(h, within)
    np.testing.assert_allclose(sub.basis_.T @ sub.basis_, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(within @ (within.T @ sub.basis_), sub.basis_, atol=1e-10)  # in the span
    np.testing.assert_allclose(sub.mean_, h.mean(0))
    with pytest.raises(ValueError, match="within must be"):
        PCASubspace(3).fit(h, within[:5])
    j = rng.normal(size=(6, 10))
    inside, null = j @ rng.normal(size=10), np.linalg.svd(j.T @ j)[0][:, -1]  # a direction J kills
    assert reachable_share([j], inside[None]) == pytest.approx(1.0)
    assert reachable_share([j], inside[None], null[:, None]) == pytest.approx(0.0, abs=1e-8)
    part = reachable_share([j, j], np.stack([inside, j @ null + rng.normal(size=6)]), within)
    assert 0.0 < part < 1.0


def test_the_training_gradient_through_the_frozen_expert_matches_finite_differences(
    tiny_policy_dir, make_env
):
    policy, obs = _tiny_policy_at_push(tiny_policy_dir, make_env, 5)
    site, width = "expert.layer.2", policy.sites["expert.layer.2"].width
    enc, noise = policy.encode(obs), policy.noise()
    weights = torch.randn(*policy.chunk_shape)

    def loss(delta):
        with policy.write(site, delta[None]):
            return (policy.decoder.decode(enc, noise)[0] * weights).sum()

    delta = (torch.randn(width) * 0.3).requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(delta), delta)
    step = 1e-2
    with torch.no_grad():
        for i in torch.randperm(width)[:6].tolist():
            e = torch.zeros(width)
            e[i] = step
            numeric = (loss(delta + e) - loss(delta - e)) / (2 * step)
            assert float(numeric) == pytest.approx(float(grad[i]), rel=0.05, abs=2e-3)


@pytest.mark.slow
def test_a_dagger_round_records_the_corrected_branch_states_and_resumes(recovery, tmp_path):
    import hashlib

    from vlashield.recovery.corrections import BehaviourConfig, train_correction
    from vlashield.recovery.dagger import collect_dagger
    from vlashield.recovery.data import RecoveryData
    from vlashield.rollout.episode import EpisodeEnvs
    from vlashield.rollout.replay import replay_stored

    ds, policy, out, _, _ = recovery
    data = _recoverable(out)

    def weights_hash():
        weights = b"".join(p.detach().numpy().tobytes() for p in policy.model.parameters())
        return hashlib.sha256(weights).hexdigest()

    before = weights_hash()
    zero, _ = train_correction(data, policy, BehaviourConfig(site="expert.layer.5", n_components=4,
                                                             hidden=16, max_epochs=1, lr=0.0))  # fmt: skip
    i = int(data.select("train")[0])
    obs = data.observation(i, policy.observation.cameras)
    policy.set_state(data.policy_state(i))
    chunk, norm = zero.chunk(policy, obs, data.rows[i]["task"])
    assert norm == 0.0 and np.array_equal(chunk, policy.predict_action_chunk(obs)[0])  # bit-identical
    model, _ = train_correction(data, policy, BehaviourConfig(site="expert.layer.5", n_components=4,
                                                              hidden=16, max_epochs=3, lr=3e-3))  # fmt: skip
    assert weights_hash() == before  # the frozen policy's weights are untouched by training
    budget = 3 * policy.n_action_steps
    summary = collect_dagger(data, ds, policy, model, tmp_path / "d1", 1, budget)
    new = RecoveryData(tmp_path / "d1")
    assert summary["round"] == 1 and sum(summary["new_points"].values()) == len(new.rows) > 0
    assert all(r["origin"] < r["step"] < r["origin"] + budget and r["step"] % policy.n_action_steps == 0
               and r["round"] == 1 and r["kind"] == "failing" for r in new.rows)  # fmt: skip
    # the first new point of a branch is the state the corrected chunk leads to from its origin
    row = next(r for r in new.rows if r["step"] == r["origin"] + policy.n_action_steps)
    e = next(e for e in ds.episodes if e["id"] == row["episode"])
    env = EpisodeEnvs(policy)(e["task"], e["variant"])
    policy.reset(int(e["seed"]))
    obs = replay_stored(env, policy.select_action, e, ds.episode_steps(e, "action"), row["origin"])
    policy.enqueue(model.chunk(policy, obs, e["task"])[0])
    for _ in range(policy.n_action_steps):
        obs, *_ = env.step(policy.select_action(obs))
    j = new.rows.index(row)
    np.testing.assert_array_equal(obs["images"]["corner"], new.arrays["images"][j, 0])
    joined = RecoveryData.union([data, new])
    assert len(joined.rows) == len(data.rows) + len(new.rows)
    assert joined.arrays["own_chunk"].shape[0] == len(joined.rows)
    stamp = (tmp_path / "d1" / "episodes.parquet").stat().st_mtime_ns
    collect_dagger(data, ds, policy, model, tmp_path / "d1", 1, budget)  # resumes: every branch is done
    assert (tmp_path / "d1" / "episodes.parquet").stat().st_mtime_ns == stamp
