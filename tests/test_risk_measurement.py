"""Phase 1 measured the way the shield needs it: pre-failure and time-matched metrics, bootstrap intervals,
split conformal bands, baselines, stored predictions, and choices that never look at the test split."""

import itertools
import json

import numpy as np
import pytest

from vlashield.risk.conformal import FunctionalConformalBand
from vlashield.risk.metrics import (
    episode_detection,
    fast_auc,
    prefailure_mask,
    shield_metrics,
    time_matched,
    weighted_auc,
)
from vlashield.stats import episode_bootstrap


def test_prefailure_mask_keeps_successes_and_steps_up_to_t_f():
    step = np.array([0, 1, 2, 3, 0, 1, 2])
    t_f = np.array([2, 2, 2, 2, -1, -1, -1])
    np.testing.assert_array_equal(prefailure_mask(step, t_f), [1, 1, 1, 0, 1, 1, 1])


def test_a_score_that_reads_the_clock_gets_half_time_matched_auc():
    # Within each 20-step bin the label is independent of the step; across bins failure gets likelier
    # with time. So the step alone separates the classes over all steps, and only the clock does.
    rng = np.random.default_rng(0)
    step = np.repeat(np.arange(0, 200, 20), 400) + np.tile(np.repeat(np.arange(20), 20), 10)
    rate = (step // 20) / 10
    y = (rng.random(len(step)) < 0.05 + 0.9 * rate).astype(int)
    score = step.astype(float)
    assert fast_auc(y, score) > 0.8  # the clock scores over all steps
    # within a bin the step still varies; with y independent of it there, the matched AUC is ~0.5
    assert time_matched(score, y, step)["auc"] == pytest.approx(0.5, abs=0.03)
    informative = y + rng.normal(0, 0.5, len(y))
    assert time_matched(informative, y, step)["auc"] > 0.85


def test_time_matched_auc_by_hand():
    # bin 0: pos {0.9}, neg {0.1, 0.5} -> AUC 1 (2 pairs); bin 1: pos {0.2, 0.4}, neg {0.3} -> 0.5 (2 pairs)
    step = np.array([0, 1, 2, 20, 21, 22])
    y = np.array([1, 0, 0, 1, 1, 0])
    score = np.array([0.9, 0.1, 0.5, 0.2, 0.4, 0.3])
    assert time_matched(score, y, step)["auc"] == pytest.approx((2 * 1.0 + 2 * 0.5) / 4)
    assert fast_auc(y, score) == pytest.approx(6 / 9)  # pooled: 6 of 9 pairs ordered right


def test_shield_metrics_drop_the_aftermath_and_average_types_unweighted():
    # Episode 0 fails at t_f = 2 (type code 2) and its aftermath (steps 3-5) scores highest; episode 1
    # fails at t_f = 1 (type 5) with a low score; episode 2 succeeds.
    step = np.array([0, 1, 2, 3, 4, 5, 0, 1, 2, 0, 1, 2])
    episode = np.repeat([0, 1, 2], [6, 3, 3])
    t_f = np.repeat([2, 1, -1], [6, 3, 3])
    ftype = np.repeat([2, 5, 0], [6, 3, 3])
    y = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0])
    score = np.array([0.1, 0.8, 0.9, 5, 5, 5, 0.0, 0.05, 5, 0.2, 0.3, 0.4])
    m = shield_metrics(score, y, ftype, step, t_f, episode)
    # kept: ep0 steps 0-2, ep1 steps 0-1, ep2 all; positives ep0 {0.8, 0.9}, ep1 {0.0, 0.05};
    # negatives {0.1, 0.2, 0.3, 0.4}
    assert m["auc_prefailure"] == pytest.approx(8 / 16)
    assert m["by_type"]["collision"]["auc"] == 1.0 and m["by_type"]["collision"]["episodes"] == 1
    assert m["wauc_types_mean"] == pytest.approx(0.5)  # (1 + 0) / 2, whatever the step counts
    assert weighted_auc(score, y, ftype) > m["auc_prefailure"]  # the aftermath inflates the all-step figure


def test_episode_detection_counts_alarms_by_t_f_only_and_gives_wilson_intervals():
    res = episode_detection(
        np.array([5, 30, -1, 3, -1]),
        np.array([True, True, True, False, False]),
        np.array([10, 20, 15, -1, -1]),
    )
    assert res["tpr"] == pytest.approx(1 / 3)  # the alarm at 30 comes after t_f = 20
    assert res["fpr"] == 0.5 and res["false_alarms"] == 1 and res["successful_episodes"] == 2
    assert res["tpr_ci95"][0] < 1 / 3 < res["tpr_ci95"][1] and res["fpr_ci95"][1] <= 1.0


def test_bootstrap_intervals_cover_a_known_value_at_about_their_nominal_rate():
    rng = np.random.default_rng(1)
    covered = 0
    trials = 120
    for _ in range(trials):
        lengths = rng.integers(5, 15, 60)
        failed = rng.random(60) < 0.4
        x = np.concatenate([rng.normal(1.0 if f else 0.0, 1.0, n) for f, n in zip(failed, lengths)])
        bounds = np.r_[0, np.cumsum(lengths)]
        slices = [slice(a, b) for a, b in itertools.pairwise(bounds)]
        is_fail = np.repeat(failed, lengths)

        def stat(i, x=x, is_fail=is_fail):
            return {"gap": x[i][is_fail[i]].mean() - x[i][~is_fail[i]].mean()}

        lo, hi = episode_bootstrap(stat, slices, failed, n_resamples=200, seed=0)["gap"]["ci95"]
        covered += lo <= 1.0 <= hi
    assert 0.85 <= covered / trials <= 1.0


def test_split_conformal_band_keeps_false_alarms_at_alpha_on_exchangeable_traces():
    rng = np.random.default_rng(2)
    alpha, fprs = 0.2, []
    for trial in range(150):
        traces = [rng.normal(0, 1, rng.integers(20, 40)).cumsum() * 0.1 for _ in range(60)]
        band = FunctionalConformalBand(alpha=alpha, horizon=40, seed=trial).fit(traces[:30])
        assert band.exact_  # 15 rollouts set the height: enough for the rank at alpha 0.2
        fprs.append(np.mean([band.first_alarm(t) >= 0 for t in traces[30:]]))
    assert np.mean(fprs) <= alpha + 0.03
    with pytest.raises(ValueError, match="at least 4"):
        FunctionalConformalBand().fit(traces[:3])


def test_per_task_strengths_and_distinct_layouts():
    from vlashield.envs.perturbations import VARIANTS, make_variant
    from vlashield.rollout.collect import PRESETS, CollectConfig

    spec = VARIANTS["joint_noise/continuous"]
    assert make_variant("joint_noise/continuous", task="pick-place").strength == spec.strength_for(
        "pick-place"
    )
    assert make_variant("joint_noise/continuous", task="drawer-open").strength == spec.strength
    assert make_variant("joint_noise/continuous", 0.5, task="pick-place").strength == 0.5
    cfg = CollectConfig(tasks=("push", "reach"), variants={"nominal": 2, "image_blur/continuous": 3})
    seeds = [s for task, _, s in cfg.episodes() if task == "push"]
    assert seeds == list(range(cfg.seed, cfg.seed + 5))  # one layout per episode
    matched = CollectConfig(
        tasks=("push",), variants={"nominal": 2, "image_blur/continuous": 3}, layouts="matched"
    )
    assert [s for *_, s in matched.episodes()] == [
        cfg.seed,
        cfg.seed + 1,
        cfg.seed,
        cfg.seed + 1,
        cfg.seed + 2,
    ]
    with pytest.raises(ValueError, match="layouts"):
        CollectConfig(layouts="shuffled").validate()
    quick, ev = ({s for *_, s in PRESETS[n].episodes()} for n in ("quick", "eval"))
    assert not quick & ev  # the eval preset's layouts are its own
    from vlashield.cli.collect_cmd import PRESET_NAMES

    assert set(PRESET_NAMES) == set(PRESETS)


def test_split_keeps_every_layout_in_one_split(tmp_path):
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "d", n_episodes=40)
    # make pairs of episodes share a layout (seed), as matched nominal / perturbed runs do
    for e in ds.episodes:
        e["seed"] = int(e["seed"]) // 2
    splits = ds.split((0.5, 0.25, 0.25), seed=4)
    where = {eid: name for name, ids in splits.items() for eid in ids}
    by_layout: dict[int, set] = {}
    for e in ds.episodes:
        by_layout.setdefault(e["seed"], set()).add(where[e["id"]])
    assert all(len(names) == 1 for names in by_layout.values())
    assert sorted(len(v) for v in splits.values()) == [10, 10, 20]


def test_split_gives_val_and_test_their_share_of_a_tasks_few_successes(tmp_path):
    """12 layouts, 3 successes, thirds: every split holds one success whatever the shuffle, where a plain
    shuffle dealt in order would leave val or test without any for some seeds."""
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "d", n_episodes=12)
    for i, e in enumerate(ds.episodes):
        e["success"] = i in (2, 5, 9)
    success = {e["id"]: e["success"] for e in ds.episodes}
    plain_missed = 0
    for seed in range(20):
        splits = ds.split((0.34, 0.33, 0.33), seed=seed)
        assert [sum(success[i] for i in splits[name]) for name in ("train", "val", "test")] == [1, 1, 1]
        assert sorted(len(v) for v in splits.values()) == [4, 4, 4]
        shuffled = [ds.episodes[i]["success"] for i in np.random.default_rng(seed).permutation(12)]
        plain_missed += not (any(shuffled[:4]) and any(shuffled[4:8]))  # test, then val, as dealt
    assert plain_missed > 0


def test_a_fresh_test_view_keeps_train_and_val_and_tests_on_every_fresh_episode(tmp_path):
    from vlashield.risk.data import load_split
    from vlashield.rollout.dataset import RolloutDataset, with_fresh_test
    from vlashield.rollout.store import StoreError
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    base = write_synthetic_rollouts(tmp_path / "base", n_episodes=40)
    fresh = write_synthetic_rollouts(tmp_path / "fresh", n_episodes=12, seed=1, first_seed=1000)
    view = with_fresh_test(base, fresh, tmp_path / "view")
    for name in ("train", "val"):
        assert view.splits()[name] == base.splits()[name]
    assert sorted(view.splits()["test"]) == sorted(e["id"] for e in fresh.episodes)
    test = load_split(view, "test")
    assert len(test.episodes) == 12
    np.testing.assert_array_equal(
        test.y, np.concatenate([fresh.episode_steps(e, "y") for e in fresh.episodes])
    )
    assert json.loads((tmp_path / "view" / "dataset.json").read_text())["test_from"].endswith("fresh")
    twin = write_synthetic_rollouts(tmp_path / "twin", n_episodes=12, seed=2)  # seeds 0-11, as in base
    with pytest.raises(StoreError, match="shares 12 episodes"):
        with_fresh_test(base, twin, tmp_path / "v2")
    manifest = json.loads((tmp_path / "fresh" / "dataset.json").read_text())
    (tmp_path / "fresh" / "dataset.json").write_text(json.dumps(manifest | {"policy_fingerprint": "other"}))
    with pytest.raises(StoreError, match="another policy"):
        with_fresh_test(base, RolloutDataset(tmp_path / "fresh"), tmp_path / "v3")


def test_predictions_round_trip_and_refuse_a_corrupt_file(tmp_path):
    from vlashield.risk.data import load_split
    from vlashield.risk.predictions import read_predictions, write_predictions
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    test = load_split(write_synthetic_rollouts(tmp_path / "d"), "test")
    score = np.arange(len(test), dtype=float)
    write_predictions(tmp_path, "clock", test, score)
    write_predictions(tmp_path, "risk_head", test, -score, p=np.full(len(test), 0.5))
    write_predictions(tmp_path, "clock", test, score + 1)  # replaces the model's rows
    preds = read_predictions(tmp_path)
    assert list(preds) == ["risk_head", "clock"]
    np.testing.assert_array_equal(preds["clock"]["score"], score + 1)
    assert np.isnan(preds["clock"]["p"]).all() and (preds["risk_head"]["p"] == 0.5).all()
    assert set(preds["clock"]["failure_type"]) <= {"none", "stall", "drop"}
    with pytest.raises(ValueError, match="scores for"):
        write_predictions(tmp_path, "clock", test, score[:-1])
    path = tmp_path / "predictions.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        read_predictions(tmp_path)


def test_post_failure_weight_masks_the_aftermath_in_the_loss(tmp_path):
    from vlashield.risk.data import load_split
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    data = load_split(write_synthetic_rollouts(tmp_path / "d"), "train")
    w = data.loss_weights(0.0)
    t_f = data.per_step("t_f")
    after = (t_f >= 0) & (data.step > t_f)
    assert after.any() and (w[after] == 0).all() and (w[~after] == 1).all()
    assert (data.loss_weights(1.0) == 1).all()


def _chosen(m: dict) -> dict:
    gate = m["gate_chosen_on_val"]["val"]
    return {
        "injection": m["injection_site"]["site"],
        "probe_best": m["probe_best"]["site"],
        "calibration": m["calibration"]["method"],
        "temperature": round(m["temperature"], 6),
        "gate": {k: gate[k] for k in ("delta_high", "delta_low", "exit_steps")},
        "tuning": {k: [r["setting"] for r in v] for k, v in m["baseline_tuning"].items()},
        "tuned": {
            k: max(v, key=lambda r: r["val_auc_time_matched"])["setting"]
            for k, v in m["baseline_tuning"].items()
        },
        "epochs": m["epochs"],
        "best_val": m["val_auc_time_matched"],
    }


@pytest.mark.slow
def test_no_choice_depends_on_the_test_split(tmp_path):
    """Replace the test split's activations with noise: every chosen setting stays the same."""
    from vlashield.risk import data, phase1
    from vlashield.risk.data import StepData
    from vlashield.risk.model import RiskHeadConfig
    from vlashield.risk.training import RiskTrainConfig
    from vlashield.rollout.synthetic import write_synthetic_rollouts

    ds = write_synthetic_rollouts(tmp_path / "data")
    cfg = RiskTrainConfig(
        head=RiskHeadConfig(window=4, channels=16, z_dim=16, heads=2), max_epochs=3, batch_size=128
    )
    clean = phase1.run_phase1(ds, tmp_path / "clean", cfg, n_resamples=10)
    (test,) = data.cached_splits(ds, "test")
    rng = np.random.default_rng(5)
    noisy = StepData(
        acts={s: rng.normal(size=a.shape).astype(np.float32) for s, a in test.acts.items()},
        **{f: getattr(test, f) for f in ("y", "ttf", "failure_type", "episode", "step", "episodes")},
    )
    key = ("test", tuple(ds.splits()["test"]))
    data._LOADED[ds][key] = noisy
    dirty = phase1.run_phase1(ds, tmp_path / "dirty", cfg, n_resamples=10)
    assert _chosen(dirty) == _chosen(clean)
    assert dirty["auc_time_matched"] != clean["auc_time_matched"]  # the test figures did change
    saved = json.loads((tmp_path / "clean" / "metrics.json").read_text())
    for name in ("clock", "context", "safe_mlp", "safe_lstm", "linear_probe"):
        assert "auc_time_matched" in saved[name] and f"{name}.auc_time_matched" in saved["intervals"]
    assert clean["clock"]["auc_time_matched"] < 0.7 < clean["clock"]["auc"]  # the planted clock signal
