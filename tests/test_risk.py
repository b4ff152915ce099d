import json

import numpy as np
import pytest
import torch

from vlashield.risk import (
    GateConfig,
    HysteresisGate,
    RiskHead,
    RiskHeadConfig,
    TemperatureScaler,
    window_indices,
)
from vlashield.risk.calibration import IsotonicCalibrator, calibrator_from_dict, choose_calibrator
from vlashield.risk.conformal import FunctionalConformalBand
from vlashield.risk.gate import gate_trace
from vlashield.risk.losses import nt_xent_loss, ttf_loss
from vlashield.risk.metrics import ece, episode_detection, weighted_auc
from vlashield.risk.training import load_risk_head, save_risk_head


def test_nt_xent_matches_hand_computation():
    z = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0]])
    labels = torch.tensor([0, 0, 1])
    tau = 0.5
    u = z / z.norm(dim=1, keepdim=True)
    s = (u @ u.T).numpy() / tau
    # Anchors 0 and 1 have one positive each (each other); anchor 2 has none and is skipped.
    l0 = -np.log(np.exp(s[0, 1]) / (np.exp(s[0, 1]) + np.exp(s[0, 2])))
    l1 = -np.log(np.exp(s[1, 0]) / (np.exp(s[1, 0]) + np.exp(s[1, 2])))
    assert float(nt_xent_loss(z, labels, tau)) == pytest.approx((l0 + l1) / 2, rel=1e-5)
    # Pulling the positives together lowers the loss.
    closer = torch.tensor([[1.0, 0.0], [0.99, 0.14], [0.0, 1.0]])
    assert nt_xent_loss(closer, labels, tau) < nt_xent_loss(z, labels, tau)
    assert float(nt_xent_loss(z, torch.tensor([0, 1, 2]), tau)) == 0.0  # no positives at all


def test_ttf_loss_ignores_masked_steps():
    pred = torch.tensor([np.log1p(10.0), 5.0, np.log1p(3.0)], requires_grad=True)
    ttf = torch.tensor([10.0, float("nan"), 0.0])
    loss = ttf_loss(pred, ttf)
    d = np.log1p(3.0)  # step 2: predicted log(1 + 3) against log(1 + 0); Huber is |d| - 0.5 for |d| > 1
    assert float(loss.detach()) == pytest.approx((0.0 + d - 0.5) / 2, rel=1e-5)
    loss.backward()
    assert pred.grad[1] == 0.0 and torch.isfinite(pred.grad).all()
    all_masked = ttf_loss(pred, torch.full((3,), float("nan")))
    assert float(all_masked.detach()) == 0.0 and all_masked.requires_grad


def test_ece_and_weighted_auc_against_hand_cases():
    p = np.array([0.1, 0.1, 0.9, 0.9])
    y = np.array([0, 1, 1, 1])
    # bin of 0.1: confidence 0.1, frequency 0.5; bin of 0.9: 0.9 vs 1.0; each holds half the steps.
    assert ece(p, y, bins=15) == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)
    score = np.array([0.9, 0.8, 0.1, 0.7, 0.2, 0.3])
    y = np.array([1, 1, 1, 0, 0, 0])
    ftype = np.array([2, 2, 5, 0, 0, 0])
    # type 2: both positives above every negative (AUC 1); type 5: below every negative (AUC 0).
    assert weighted_auc(score, y, ftype) == pytest.approx((2 * 1.0 + 1 * 0.0) / 3)


def test_temperature_scaling_fixes_overconfidence():
    rng = np.random.default_rng(0)
    true_logit = rng.normal(0, 1.5, 20_000)
    y = (rng.random(20_000) < 1 / (1 + np.exp(-true_logit))).astype(float)
    logits = 4.0 * true_logit  # overconfident by a factor of 4
    scaler = TemperatureScaler().fit(logits[:10_000], y[:10_000])
    assert scaler.temperature_ == pytest.approx(4.0, rel=0.1)
    test_logits, test_y = logits[10_000:], y[10_000:]
    assert scaler.nll(test_logits, test_y, scaler.temperature_) < scaler.nll(test_logits, test_y)
    assert ece(scaler.predict_proba(test_logits), test_y) < ece(1 / (1 + np.exp(-test_logits)), test_y)
    with pytest.raises(ValueError, match="finite"):
        scaler.fit(np.array([0.0, np.nan]), np.array([0, 1]))


def test_isotonic_fixes_a_miscalibration_no_temperature_can_and_is_chosen_for_it():
    rng = np.random.default_rng(1)
    logit = rng.normal(0, 2, 20_000)
    true_p = np.where(logit > 0, 0.9, 0.3)  # a step: no sigmoid(logit / T) follows it
    y = (rng.random(20_000) < true_p).astype(float)
    episode = np.repeat(np.arange(200), 100)
    chosen, cv_ece = choose_calibrator(logit[:10_000], y[:10_000], episode[:10_000])
    assert chosen.method == "isotonic" and cv_ece["isotonic"] < cv_ece["temperature"]
    assert ece(chosen.predict_proba(logit[10_000:]), y[10_000:]) < 0.03
    restored = calibrator_from_dict(json.loads(json.dumps(chosen.to_dict())))
    np.testing.assert_array_equal(restored.predict_proba(logit), chosen.predict_proba(logit))
    assert np.all(np.diff(chosen.predict_proba(np.sort(logit))) >= 0)  # order kept: AUC unchanged
    with pytest.raises(ValueError, match="non-decreasing"):
        calibrator_from_dict({"method": "isotonic", "logit_knots": [1.0, 0.0], "p_knots": [0.1, 0.2]})
    with pytest.raises(ValueError, match=">= 4 episodes"):
        choose_calibrator(logit[:10], y[:10], episode[:10])


def test_windows_at_episode_start_are_edge_padded():
    starts = np.array([0, 0, 0, 3, 3, 3, 3])
    np.testing.assert_array_equal(
        window_indices(np.array([0, 2, 3, 6]), starts, 3), [[0, 0, 0], [0, 1, 2], [3, 3, 3], [4, 5, 6]]
    )


def small_head(**kw):
    torch.manual_seed(0)
    kw = {"time_input": True, **kw}  # the step-reading head, unless a test asks otherwise
    cfg = RiskHeadConfig(sites={"a": 6, "b": 4}, window=5, channels=16, z_dim=8, heads=2, **kw)
    return RiskHead(cfg).eval()


def test_risk_head_shapes_and_start_of_episode_window():
    head = small_head()
    first = {"a": torch.randn(1, 6), "b": torch.randn(1, 4)}
    window = {k: v[:, None].expand(1, 5, -1).clone() for k, v in first.items()}  # step 0, edge-padded
    out = head(window, torch.tensor([0]))
    assert out["logit"].shape == (1,) and out["log_ttf"].shape == (1,) and out["z"].shape == (1, 8)
    batch = {k: torch.randn(3, 5, v.shape[-1]) for k, v in first.items()}
    risk = head.risk(batch, torch.tensor([0, 50, 199]))
    assert risk.shape == (3,) and np.all((risk > 0) & (risk < 1))
    # the episode step is an input: the same activations later in the episode score differently
    same = {k: v[:1].expand(2, -1, -1) for k, v in batch.items()}
    assert not torch.allclose(*head(same, torch.tensor([0, 150]))["logit"])


@pytest.mark.parametrize(("causal", "field"), [(False, 8), (True, 15)])
def test_temporal_cnn_reads_exactly_its_receptive_field_and_matches_the_full_window(causal, field):
    from vlashield.risk.model import TemporalCNN

    torch.manual_seed(0)
    cnn = TemporalCNN(16, dropout=0.3, causal=causal).eval()
    x = torch.randn(4, 16, 16)
    cropped = cnn(x)
    rf, cnn.receptive_field = cnn.receptive_field, x.shape[1]  # convolve the whole window
    assert rf == field and torch.equal(cnn(x), cropped)
    cnn.receptive_field = rf
    older = x.clone()
    older[:, :-rf] += 5.0  # steps before the receptive field do not matter ...
    assert torch.equal(cnn(older), cropped)
    oldest_read = x.clone()
    oldest_read[:, -rf] += 5.0  # ... its first step does
    assert not torch.allclose(cnn(oldest_read), cropped)


@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("length", [16, 8, 5, 1])
def test_temporal_cnn_in_eval_computes_only_what_reaches_the_last_step_and_matches_the_dense_convolutions(
    causal, length
):
    from vlashield.risk.model import TemporalCNN

    torch.manual_seed(1)
    cnn = TemporalCNN(16, dropout=0.0, causal=causal)
    x = torch.randn(3, length, 16)
    dense = cnn.train()(x)  # training convolves the whole crop (dropout 0: deterministic)
    sparse = cnn.eval()(x)
    torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-6)
    _, plan = cnn._plans[min(length, cnn.receptive_field)]
    assert [len(residual) for _, residual in plan][-1] == 1  # the last layer at the last step only
    if length >= cnn.receptive_field and not causal:
        assert [len(residual) for _, residual in plan] == [4, 2, 1]


def test_risk_head_without_time_input_ignores_step():
    head = small_head(time_input=False)
    x = {"a": torch.randn(2, 5, 6), "b": torch.randn(2, 5, 4)}
    torch.testing.assert_close(head(x)["logit"], head(x, torch.tensor([3, 180]))["logit"])


def test_risk_head_refuses_mismatched_inputs():
    head = small_head()
    good = {"a": torch.randn(2, 5, 6), "b": torch.randn(2, 5, 4)}
    step = torch.tensor([0, 1])
    with pytest.raises(ValueError, match=r"reads sites \['a', 'b'\]"):
        head({"a": good["a"], "c": good["b"]}, step)
    with pytest.raises(ValueError, match=r"site b: expected windows \(B, 5, 4\)"):
        head({"a": good["a"], "b": torch.randn(2, 5, 7)}, step)
    bad = good["a"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="site a: activations hold NaN"):
        head({"a": bad, "b": good["b"]}, step)
    infinite = good["b"].clone()
    infinite[1, 4, 0], infinite[1, 4, 1] = float("inf"), float("-inf")
    with pytest.raises(ValueError, match="site b: activations hold NaN or inf"):
        head({"a": good["a"], "b": infinite}, step)
    huge = {"a": torch.full((2, 5, 6), 3e38), "b": good["b"]}  # finite, though a float32 sum overflows
    assert head(huge, step)["logit"].shape == (2,)  # not refused
    with pytest.raises(ValueError, match="reads the episode step too"):
        head(good)
    with pytest.raises(ValueError, match=r"step must be \(B,\) = \(2,\)"):
        head(good, torch.tensor([0, 1, 2]))


def test_saved_head_round_trips_and_refuses_other_policy_or_corruption(tmp_path):
    head = small_head(policy_fingerprint="abc")
    head.calibration = IsotonicCalibrator().fit(np.linspace(-3, 3, 50), np.arange(50) % 3 == 0)
    save_risk_head(head, tmp_path)
    loaded = load_risk_head(tmp_path, policy_fingerprint="abc")
    x = {"a": torch.randn(2, 5, 6), "b": torch.randn(2, 5, 4)}
    step = torch.tensor([4, 120])
    np.testing.assert_allclose(loaded.risk(x, step), head.risk(x, step))
    assert loaded.calibration.method == "isotonic"
    with pytest.raises(ValueError, match="risk head for policy abc, not for this policy"):
        load_risk_head(tmp_path, policy_fingerprint="other")
    meta = json.loads((tmp_path / "risk_head.json").read_text())
    meta["calibration"] = {"method": "platt"}
    (tmp_path / "risk_head.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown calibration 'platt'"):
        load_risk_head(tmp_path)
    weights = tmp_path / "risk_head.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_risk_head(tmp_path)
    (tmp_path / "risk_head.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"risk_head\.json is corrupt"):
        load_risk_head(tmp_path)


def test_gate_choice_bounds_the_false_alarm_rate_where_validation_can():
    from vlashield.risk.gate import best_at_fpr, bound_reachable

    assert not bound_reachable(34, 0.1) and bound_reachable(35, 0.1)
    # 100 successes: 8 false alarms pass the point rule (0.08) but not the bound (Wilson upper 0.15)
    rows = [
        {"episode_fpr": 0.08, "episode_fpr_ci95": [0.04, 0.15], "episode_tpr": 0.7, "median_lead_steps": 20},
        {"episode_fpr": 0.01, "episode_fpr_ci95": [0.002, 0.054], "episode_tpr": 0.5, "median_lead_steps": 9},
    ]
    assert best_at_fpr(rows, 0.1)["episode_tpr"] == 0.7
    assert best_at_fpr(rows, 0.1, bound=True)["episode_tpr"] == 0.5
    assert best_at_fpr(rows, 0.005, bound=True) is None
    rows[0]["step_fpr"], rows[1]["step_fpr"] = 0.03, 0.004  # per step: only the second is <= 0.01
    assert best_at_fpr(rows, 0.01, per_step=True)["episode_tpr"] == 0.5


def test_hysteresis_gate_enters_high_and_exits_after_k_low_steps():
    p = np.array([0.2, 0.95, 0.6, 0.4, 0.6, 0.4, 0.4, 0.4, 0.1, 0.92])
    active = gate_trace(p, GateConfig(delta_high=0.9, delta_low=0.5, exit_steps=3))
    # enters at 1; 0.6 keeps it; 0.4 counts 1, 0.6 resets; three 0.4s exit at step 7; re-enters at 9.
    np.testing.assert_array_equal(active, [0, 1, 1, 1, 1, 1, 1, 0, 0, 1])
    with pytest.raises(ValueError, match="delta_low <= delta_high"):
        HysteresisGate(GateConfig(delta_high=0.5, delta_low=0.6))
    with pytest.raises(ValueError, match="finite"):
        HysteresisGate(GateConfig()).step(float("nan"))


def test_conformal_band_bounds_false_alarms_on_exchangeable_successes():
    rng = np.random.default_rng(0)
    traces = [rng.normal(0, 1, rng.integers(30, 60)).cumsum() * 0.1 for _ in range(400)]
    band = FunctionalConformalBand(alpha=0.1, horizon=60).fit(traces[:200])
    held_out = np.array([band.first_alarm(t) for t in traces[200:]])
    assert (held_out >= 0).mean() <= 0.15  # <= alpha up to sampling error
    rising = np.linspace(0, 10, 60)
    assert 0 <= band.first_alarm(rising) < 60
    res = episode_detection(
        np.array([5, -1, 20, 3]), np.array([True, True, True, False]), np.array([10, 50, 15, -1])
    )
    assert res["tpr"] == pytest.approx(1 / 3) and res["fpr"] == 1.0 and res["lead_steps"] == 5


@pytest.mark.slow
def test_phase1_pipeline_on_planted_signal(tmp_path):
    from vlashield.risk.phase1 import run_phase1
    from vlashield.risk.training import RiskTrainConfig
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data")
    cfg = RiskTrainConfig(
        head=RiskHeadConfig(window=4, channels=16, z_dim=16, heads=2), max_epochs=6, batch_size=128
    )
    m = run_phase1(ds, tmp_path / "run", cfg)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    from vlashield.report.summary import PHASE1_KEYS

    for key in PHASE1_KEYS:  # every Phase 1 figure summary.json reads
        assert key in saved, key
    assert m["wauc"] > 0.8 and m["safe_auc"] > 0.7  # the planted drift is readable
    assert m["ttf_pearson"] > 0.3
    assert m["injection_site"]["site"] in ("expert.layer.1", "expert.layer.5")
    assert set(m["safe_mlp"]) >= {"auc", "tpr", "fpr", "balanced_accuracy", "detection_time"}
    for fig in (
        "figure2_probe_auc",
        "figure3_lda",
        "figure5_reliability",
        "figure6_gate_sweep",
        "training_curves",
    ):
        assert (tmp_path / "run" / f"{fig}.png").stat().st_size > 1000
    assert "Injection site" in (tmp_path / "run" / "summary.md").read_text()
    chosen = m["gate_chosen_on_val"]  # the deployable operating point: picked on val, reported on test
    assert chosen["val"]["episode_fpr"] <= 0.1
    assert [chosen["test"][k] for k in ("delta_high", "delta_low", "exit_steps")] == [
        chosen["val"][k] for k in ("delta_high", "delta_low", "exit_steps")
    ]
    head = load_risk_head(tmp_path / "run", policy_fingerprint="synthetic00000000")
    assert head.calibration.method == m["calibration"]["method"]
    assert set(m["calibration"]["val_ece_cross_fitted"]) == {"temperature", "isotonic"}


@pytest.mark.slow
def test_phase1_commands_and_their_errors(tmp_path, capsys):
    from vlashield.cli.main import main
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    data = str(tmp_path / "data")
    write_synthetic_rollouts(tmp_path / "data", n_episodes=40)
    run = str(tmp_path / "run")
    assert main(["probe", data, "--out", run]) == 0
    assert (
        main(["train-risk", data, "--out", run, "--epochs", "2", "--window", "4", "--losses", "bce,ttf"]) == 0
    )
    assert main(["calibrate", data, "--run", run]) == 0
    assert main(["sweep-gate", data, "--run", run]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["losses"] == ["bce", "ttf"] and metrics["temperature"] > 0
    assert {"injection_site", "probes", "gate_chosen_on_val", "gate_best_on_test_sweep", "wauc"} <= set(
        metrics
    )
    assert {"auc_time_matched", "auc_prefailure", "wauc_types_mean", "ttf_pearson_prefailure"} <= set(metrics)
    sweep = json.loads((tmp_path / "run" / "gate_sweep.json").read_text())
    assert all(r["delta_low"] <= r["delta_high"] for r in sweep) and len(sweep) > 50
    assert {0.9, 0.95, 0.99} <= {r["delta_high"] for r in sweep}  # 0.01 steps where calibrated risk piles up
    assert "gate chosen on val, on test" in capsys.readouterr().out
    assert main(["baselines", data, "--run", run]) == 0
    assert main(["intervals", data, "--run", run, "--resamples", "20"]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    stat = metrics["intervals"]["margin_over_safe_lstm.auc_time_matched"]
    assert np.isfinite(stat["value"]) and stat["ci95"][0] <= stat["ci95"][1]
    assert "risk_head.auc_time_matched" in capsys.readouterr().out
    # A risk head made for another policy's activations is refused by name.
    meta_path = tmp_path / "run" / "risk_head.json"
    meta = json.loads(meta_path.read_text())
    meta["config"]["policy_fingerprint"] = "0123456789abcdef"
    meta_path.write_text(json.dumps(meta))
    assert main(["calibrate", data, "--run", run]) == 2
    assert (
        "risk head for policy 0123456789abcdef, not for this policy (synthetic00000000)"
        in capsys.readouterr().err
    )
    assert main(["train-risk", data, "--out", run, "--losses", "bce,focal"]) == 2
    assert "subset of ('bce', 'ttf', 'ntxent')" in capsys.readouterr().err


@pytest.mark.slow
def test_ablation_writes_table3_with_the_step_input_run(tmp_path, capsys):
    from vlashield.cli.main import main
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    data = str(tmp_path / "data")
    write_synthetic_rollouts(tmp_path / "data", n_episodes=40)
    assert main(["ablate-risk", data, "--out", str(tmp_path / "abl"), "--epochs", "1", "--window", "4"]) == 0
    table = json.loads((tmp_path / "abl" / "table3.json").read_text())
    assert list(table) == ["A", "B", "C", "D", "C+step"]
    assert table["D"]["losses"] == ["ntxent"] and table["C+step"]["losses"] == table["C"]["losses"]
    reads_step = {
        name: json.loads((tmp_path / "abl" / f"run_{name}" / "risk_head.json").read_text())["config"][
            "time_input"
        ]
        for name in table
    }
    assert reads_step == {"A": False, "B": False, "C": False, "D": False, "C+step": True}
    assert "| C+step | bce + ttf + ntxent | activations + step |" in capsys.readouterr().out
    run = tmp_path / "plain"
    assert main(["train-risk", data, "--out", str(run), "--epochs", "1", "--step-input"]) == 0
    assert json.loads((run / "risk_head.json").read_text())["config"]["time_input"] is True


def test_step_data_refuses_nan_activations_and_ragged_arrays():
    from vlashield.risk.data import StepData

    acts = np.zeros((4, 3), dtype=np.float32)
    acts[2, 1] = np.nan
    fields = dict(
        y=np.zeros(4, np.int8),
        ttf=np.full(4, np.nan, np.float32),
        failure_type=np.zeros(4, np.int8),
        episode=np.zeros(4, np.int32),
        step=np.arange(4, dtype=np.int32),
        episodes=[{}],
    )
    with pytest.raises(
        ValueError, match=r"activations of expert\.layer\.3 hold non-finite values in 1 steps"
    ):
        StepData(acts={"expert.layer.3": acts}, **fields)
    with pytest.raises(ValueError, match="has 3 steps, labels have 4"):
        StepData(acts={"expert.layer.3": np.zeros((3, 3), np.float32)}, **fields)


def test_asking_for_tensorboard_without_it_says_what_to_install(tmp_path, monkeypatch):
    import builtins

    from vlashield.risk.training import _Curves

    real_import = builtins.__import__

    def no_tensorboard(name, *args, **kw):
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError("no tensorboard")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    with pytest.raises(RuntimeError, match="pip install tensorboard"):
        _Curves(tmp_path, "tensorboard", {})


def test_split_order_does_not_depend_on_which_shard_holds_an_episode(tmp_path, monkeypatch):
    """Shards and rows in another order (as other Ray workers would have written them): the same episode
    order, the same split episodes and the same step data."""
    from vlashield.risk.data import load_split
    from vlashield.rollout import dataset as D
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data", n_episodes=12)
    first, ids = load_split(ds, "train"), [e["id"] for e in ds.split_episodes("train")]
    real = D.open_shards

    def other_order(path):
        shards = real(path)
        for shard in shards:
            shard.episodes = shard.episodes[::-1]
        return shards[::-1]

    monkeypatch.setattr(D, "open_shards", other_order)
    again = D.RolloutDataset(ds.path)
    assert [e["id"] for e in again.split_episodes("train")] == ids
    assert [e["id"] for e in again.episodes] == [e["id"] for e in ds.episodes]
    np.testing.assert_array_equal(
        first.acts["expert.layer.1"], load_split(again, "train").acts["expert.layer.1"]
    )
    np.testing.assert_array_equal(first.y, load_split(again, "train").y)


def test_too_small_for_phase1_names_the_short_split(tmp_path):
    from vlashield.risk.phase1 import too_small_for_phase1
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data")
    assert too_small_for_phase1(ds) is None  # 30 / 15 / 15 episodes, both outcomes in val and test
    ds.split((0.96, 0.02, 0.02))  # one episode each in val and test
    assert "split has" in too_small_for_phase1(ds) and "needs >= 2 and >= 1" in too_small_for_phase1(ds)


def test_phase1_stages_share_one_read_of_each_split_until_it_changes(tmp_path):
    from vlashield.risk.data import cached_splits
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data")
    (first,) = cached_splits(ds, "train")
    assert cached_splits(ds, "val", "train")[1] is first
    ds.split((0.6, 0.2, 0.2), seed=1)  # a new split is read afresh
    (again,) = cached_splits(ds, "train")
    assert again is not first and len(again.episodes) != len(first.episodes)


@pytest.mark.slow
def test_training_keeps_the_averaged_weights_of_the_lowest_validation_bce(tmp_path):
    import csv

    from vlashield.risk.data import cached_splits
    from vlashield.risk.training import RiskTrainConfig, _evaluate, train_risk_head
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    train, val = cached_splits(write_synthetic_rollouts(tmp_path / "data"), "train", "val")
    head_cfg = RiskHeadConfig(window=4, channels=16, z_dim=16, heads=2)
    logs = {}
    for decay in (0.0, 0.9):
        cfg = RiskTrainConfig(head=head_cfg, max_epochs=4, patience=4, batch_size=128, ema_decay=decay)
        run = tmp_path / f"run{decay}"
        head = train_risk_head(cfg, train, val, run)
        with (run / "train_log.csv").open() as f:
            logs[decay] = [float(r["val_bce"]) for r in csv.DictReader(f)]
        # the saved weights are the judged ones (the average, when on) of the epoch with the lowest val BCE
        assert _evaluate(head, cfg, val, cfg.seed)["val_bce"] == pytest.approx(min(logs[decay]), rel=1e-4)
    assert logs[0.0] != logs[0.9]  # the average is what was judged
    assert RiskTrainConfig(losses=("ntxent",)).selected_on == "val_loss"  # Run D has no BCE
    with pytest.raises(ValueError, match="ema_decay"):
        RiskTrainConfig(ema_decay=1.0).validate()


@pytest.mark.parametrize("lookahead", [3, 12])  # shorter and longer than the head's 5-step window
def test_monitor_lookahead_reads_what_step_by_step_pushes_read(lookahead):
    from vlashield.risk.monitor import RiskMonitor

    head = small_head()
    rng = np.random.default_rng(0)
    stepwise, batched = RiskMonitor(head), RiskMonitor(head, lookahead=lookahead)
    record = {}
    for t in range(2 * lookahead + 2):
        fresh = t % lookahead == 0  # a chunk's record repeats until the next chunk
        if fresh:
            record = {"a": rng.normal(size=6), "b": rng.normal(size=4)}
        a, b = stepwise.push(record, fresh=True), batched.push(record, fresh=fresh)
        assert a.step == b.step and a.p == pytest.approx(b.p, abs=1e-6), t
