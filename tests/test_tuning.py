"""tune-shield: candidate shields at gate levels chosen on val, per-task thresholds."""

import json

import numpy as np
import pytest

from vlashield.shield import ShieldGateConfig


def test_tuning_candidates_are_remedies_at_gate_levels_chosen_on_val(tiny_run, tmp_path):
    import shutil

    from vlashield.evaluation.tuning import candidate_configs, choose, gate_levels

    ds, run = tiny_run
    run = shutil.copytree(run, tmp_path / "run")
    assert list(gate_levels(run)) == ["val"]  # no val sweep: only Phase 1's setting
    row = {"delta_low": 0.2, "exit_steps": 1, "episode_tpr": 0.5, "median_lead_steps": 3}
    rows = [
        row | {"delta_high": 0.5, "step_fpr": 0.01},
        row | {"delta_high": 0.3, "step_fpr": 0.04, "episode_tpr": 0.7},
    ]
    (run / "gate_sweep_val.json").write_text(json.dumps(rows))
    levels = gate_levels(run)
    assert list(levels) == ["val", "fpr0.05"]  # fpr0.02 picks 0.5: Phase 1's setting, dropped
    assert levels["fpr0.05"].delta_high == 0.3
    configs = candidate_configs(run, ds, ("paper", "resample", "resample@fpr0.02", "retry@fpr0.05"))
    assert list(configs) == ["paper", "resample", "retry@fpr0.05"]
    assert configs["retry@fpr0.05"].gate.delta_high == 0.3
    assert configs["retry@fpr0.05"].actuators.actuators == ("retry",)
    assert configs["paper"].gate.persistence == 2 and configs["resample"].gate.persistence == 1
    with pytest.raises(ValueError, match=r"unknown candidate 'resample@fpr0\.5'"):
        candidate_configs(run, ds, ("resample@fpr0.5",))
    summaries = {
        "handover@fpr0.05": {"perturbed_delta": 0.3, "nominal_delta": 0.0, "calls": 0.2},
        "resample@fpr0.05": {"perturbed_delta": 0.1, "nominal_delta": -0.03, "calls": 0.4},
        "retry": {"perturbed_delta": 0.02, "nominal_delta": 0.0, "calls": 0.25},
        "residual": {"perturbed_delta": 0.02, "nominal_delta": 0.0, "calls": 0.26},
    }
    assert choose(summaries) == "retry"  # handover never; nominal loss > 0.02 out; tie: fewer calls
    task = candidate_configs(run, ds, ("resample@task",))["resample@task"].gate
    assert (task.delta_low, task.exit_steps) == (levels["val"].delta_low, levels["val"].exit_steps)
    assert set(task.task_delta_high) <= {"push"}


def test_task_conditioned_thresholds_are_chosen_per_task_on_val(monkeypatch):
    """Task a: its failure's risk rises to 0.9, its success stays at 0.3; task b: its success sits at
    0.97. Each task gets the threshold its own val traces allow at per-step FPR <= 0.05."""
    from vlashield.evaluation import tuning
    from vlashield.risk.data import StepData

    n = 60
    rise = np.r_[np.full(30, 0.1), np.linspace(0.1, 0.9, 30)]
    traces = {
        ("a", True): np.full(n, 0.3),
        ("a", False): rise,
        ("b", True): np.full(n, 0.97),
        ("b", False): rise,
    }
    episodes = [{"task": t, "success": ok, "t_f": -1 if ok else n - 1} for (t, ok) in traces]
    y = np.concatenate([np.zeros(n) if ok else (np.arange(n) >= n - 31) for (_, ok) in traces]).astype(
        np.int8
    )
    val = StepData(
        acts={},
        y=y,
        ttf=np.zeros(len(y), np.float32),
        failure_type=np.zeros(len(y), np.int8),
        episode=np.repeat(np.arange(4), n).astype(np.int32),
        step=np.tile(np.arange(n), 4).astype(np.int32),
        episodes=episodes,
    )
    monkeypatch.setattr(
        tuning, "_val_risk", lambda dataset, run: (val, np.concatenate(list(traces.values())))
    )
    thresholds = tuning.task_thresholds(None, None, ShieldGateConfig(0.5, 0.2, 1), 0.05)
    assert 0.3 < thresholds["a"] <= 0.9  # above the success's risk, low enough to catch the failure
    assert thresholds.get("b", 1.0) > 0.97  # nothing below the success's risk keeps the budget


def test_tuning_without_a_gate_chosen_on_val_says_what_to_do(tmp_path):
    """A Phase 1 run whose val split left no gate setting (too few successes or failures there): tuning
    refuses, naming the rule and the remedies instead of starting from nothing."""
    from vlashield.evaluation.tuning import gate_levels

    chosen = {"max_episode_fpr": 0.1, "fpr_rule": "point estimate (val has 0 successes)", "val": None}
    (tmp_path / "metrics.json").write_text(json.dumps({"gate_chosen_on_val": chosen}))
    with pytest.raises(
        ValueError, match=r"val has 0 successes.*val needs both successes and failures"
    ) as err:
        gate_levels(tmp_path)
    assert "--fractions" in str(err.value) and "rerun `vla-shield phase1`" in str(err.value)
