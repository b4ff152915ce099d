"""The paired closed-loop evaluation: its table on hand-made pairs, and a kill -9 that resumes exactly."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from vlashield.evaluation.closed_loop import (
    ClosedLoopConfig,
    closed_loop_markdown,
    closed_loop_rows,
    pair_outcomes,
)
from vlashield.io import ResumableRows, read_jsonl
from vlashield.shield.artifact import shield_id


def pair(task, family, seed, base, shield, tp=0, fp=0, pos=10, neg=10, entries=0, halted=False):
    return {
        "task": task,
        "family": family,
        "seed": seed,
        "base": {"success": base, "length": 20, "policy_calls": 5},
        "shield_success": shield,
        "halted": halted,
        "faults": [],
        "shield_length": 20,
        "entries": entries,
        "tp": tp,
        "fp": fp,
        "pos": pos,
        "neg": neg,
        "policy_calls": 10,
    }


def test_rows_count_rescues_harms_and_per_step_rates():
    pairs = [
        pair("push", "action_noise", 0, False, True, tp=4, fp=1, entries=1),  # rescue
        pair("push", "action_noise", 1, True, False, fp=3, entries=2),  # harm
        pair("push", "action_noise", 2, False, True, tp=2, entries=1),  # rescue
        pair("push", "action_noise", 3, True, True),
        pair("reach", "action_noise", 0, False, False, halted=True, entries=1),
        pair("push", "nominal", 0, True, True),
    ]
    rows = closed_loop_rows(pairs)
    cell = next(r for r in rows if r["task"] == "push" and r["perturbation"] == "action_noise")
    assert (cell["n"], cell["rescues"], cell["harms"]) == (4, 2, 1)
    assert cell["shield_sr"] == 0.75 and cell["base_sr"] == 0.5 and cell["delta_sr"] == 0.25
    assert cell["tpr"] == pytest.approx(6 / 40) and cell["fpr"] == pytest.approx(4 / 40)
    assert cell["precision"] == pytest.approx(6 / 10) and cell["trigger_rate"] == 0.75
    assert cell["policy_calls_per_step"] == 0.5 and cell["base_policy_calls_per_step"] == 0.25
    assert cell["p_value"] == 1.0  # 2 vs 1 discordant pairs
    lo, hi = cell["delta_ci95"]
    assert lo < 0.25 < hi
    family = next(r for r in rows if r["task"] == "all" and r["perturbation"] == "action_noise")
    assert family["n"] == 5 and family["halts"] == 1
    assert [r["perturbation"] for r in rows if r["task"] == "all"] == ["nominal", "action_noise"]
    assert "| all | action_noise | 5 |" in closed_loop_markdown(rows)
    # the compact rows a results file keeps: every pair once, its outcomes; a row's counts rebuilt from them
    kept = pair_outcomes(pairs)
    assert len(kept) == len(pairs) and kept[0]["task"] == "push" and kept[-1]["task"] == "reach"
    cell_pairs = [k for k in kept if k["task"] == "push" and k["family"] == "action_noise"]
    assert sum(k["shield"] and not k["base"] for k in cell_pairs) == cell["rescues"]
    assert sum(k["base"] and not k["shield"] for k in cell_pairs) == cell["harms"]
    assert not any(k["rectified"] for k in kept) and kept[0]["shield_length"] == 20


def test_a_variant_can_stand_in_for_a_family_with_rows_of_its_own():
    ClosedLoopConfig(families=("nominal", "image_blur/intermittent50")).validate()
    with pytest.raises(ValueError, match="unknown families \\['image_blur/sometimes'\\]"):
        ClosedLoopConfig(families=("image_blur/sometimes",)).validate()
    variant = "image_blur/intermittent50"
    pairs = [pair("push", variant, 0, False, True), pair("push", variant, 1, True, True)]
    rows = closed_loop_rows([*pairs, pair("push", "image_blur", 0, False, False)])
    assert [r["perturbation"] for r in rows if r["task"] == "all"] == ["image_blur", variant]
    row = next(r for r in rows if r["task"] == "all" and r["perturbation"] == variant)
    assert (row["n"], row["rescues"], row["delta_sr"]) == (2, 1, 0.5)


def test_shield_id_follows_what_is_loaded_not_the_fit_reports(tmp_path):
    (tmp_path / "corrector").mkdir()
    (tmp_path / "shield.json").write_text("{}")
    (tmp_path / "corrector" / "flow.safetensors").write_bytes(b"\x00\x01")
    first = shield_id(tmp_path)
    (tmp_path / "value_gate_fit.json").write_text('{"val": 1}')
    assert shield_id(tmp_path) == first
    (tmp_path / "corrector" / "flow.safetensors").write_bytes(b"\x00\x02")
    assert shield_id(tmp_path) != first


def test_read_jsonl_drops_a_torn_last_line(tmp_path):
    path = tmp_path / "pairs.jsonl"
    path.write_text(json.dumps({"a": 1}) + "\n" + '{"a": 2')
    assert read_jsonl(path) == [{"a": 1}]


def test_resumable_rows_resume_past_a_torn_line_and_only_for_their_own_config(tmp_path):
    """A row appended after a torn one is read back (the torn line goes from the file on opening, not
    glued to the next row); a ``.json`` log of another config starts afresh."""
    path = tmp_path / "pairs.jsonl"
    path.write_text(json.dumps({"seed": 1, "ok": True}) + "\n" + '{"seed": 2, "o')
    log = ResumableRows(path, ("seed",))
    assert (1,) in log and (2,) not in log
    log.append({"seed": 2, "ok": False})
    again = ResumableRows(path, ("seed",))
    assert again.rows == [{"seed": 1, "ok": True}, {"seed": 2, "ok": False}] and again.done == {(1,), (2,)}

    rows = tmp_path / "rows.json"
    ResumableRows(rows, ("episode", "step"), {"budget": (4, 8)}).append({"episode": "e0", "step": 3})
    assert ResumableRows(rows, ("episode", "step"), {"budget": (4, 8)}).done == {("e0", 3)}
    assert ResumableRows(rows, ("episode", "step"), {"budget": (4, 9)}).rows == []


EVALUATE = """
import sys
from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
from vlashield.rollout.labels import LabelConfig
cfg = ClosedLoopConfig(policy=sys.argv[1], tasks=("push",), families=("nominal", "action_noise"), episodes=1,
                       labels=LabelConfig(timeout_rule="stall"))
evaluate_shield(sys.argv[2], cfg, sys.argv[3], workers=0)
"""


@pytest.mark.slow
def test_evaluate_is_paired_and_resumes_after_kill_9_with_identical_results(
    tmp_path, tiny_run, tiny_policy_dir
):
    from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.labels import LabelConfig
    from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig, build_shield, save_shield

    _, run = tiny_run
    policy = load_policy(tiny_policy_dir)
    gate = ShieldGateConfig(delta_high=0.5, delta_low=0.2, exit_steps=2)
    shield = build_shield(run, policy, ShieldConfig(gate, ActuatorConfig(actuators=("residual", "replan"))))
    save_shield(shield, tmp_path / "shield", run)
    cfg = ClosedLoopConfig(
        policy=tiny_policy_dir,
        tasks=("push",),
        families=("nominal", "action_noise"),
        episodes=1,
        labels=LabelConfig(timeout_rule="stall"),
    )
    whole = evaluate_shield(tmp_path / "shield", cfg, tmp_path / "whole", workers=0)
    pairs = read_jsonl(tmp_path / "whole" / "pairs.jsonl")
    assert len(pairs) == 2 and all(
        p["diverged_at"] == -1 or p["diverged_at"] > p["first_entry"] for p in pairs
    )
    assert sum(r["n"] for r in whole["rows"] if r["task"] == "all") == 2

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", EVALUATE, tiny_policy_dir, str(tmp_path / "shield"), str(killed)],
        start_new_session=True,
    )
    try:
        deadline = time.time() + 300
        while time.time() < deadline and len(read_jsonl(killed / "pairs.jsonl")) < 1:
            time.sleep(0.2)
        assert proc.poll() is None, "the evaluation finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    done = len(read_jsonl(killed / "pairs.jsonl"))
    assert done == 1
    resumed = evaluate_shield(tmp_path / "shield", cfg, killed, workers=0)

    def outcomes(rows):  # everything but the wall time per step
        return [{k: v for k, v in r.items() if k != "ms_per_step"} for r in rows]

    assert outcomes(resumed["rows"]) == outcomes(whole["rows"])
    with pytest.raises(ValueError, match="another shield or config"):
        evaluate_shield(tmp_path / "shield", ClosedLoopConfig(policy=tiny_policy_dir, episodes=1), killed)


def test_a_handover_shield_is_refused_on_tasks_without_a_scripted_expert(tmp_path, tiny_run, tiny_policy_dir):
    from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
    from vlashield.policies.factory import load_policy
    from vlashield.policies.scripted import has_scripted_expert
    from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig, build_shield, save_shield

    assert has_scripted_expert("push") and has_scripted_expert("libero_spatial/0")
    assert not has_scripted_expert("libero_spatial/4") and not has_scripted_expert("libero_10/3")
    _, run = tiny_run
    gate = ShieldGateConfig(delta_high=0.5, delta_low=0.2)
    config = ShieldConfig(gate, ActuatorConfig(actuators=("handover",)))
    save_shield(build_shield(run, load_policy(tiny_policy_dir), config), tmp_path / "shield", run)
    cfg = ClosedLoopConfig(policy=tiny_policy_dir, tasks=("push", "libero_10/3"), episodes=1)
    with pytest.raises(ValueError, match=r"scripted expert, which tasks \['libero_10/3'\] do not have"):
        evaluate_shield(tmp_path / "shield", cfg, tmp_path / "out", workers=0)
    assert not (tmp_path / "out").exists()  # refused before anything ran or was written


@pytest.mark.slow
def test_a_pair_whose_knock_comes_at_another_step_in_the_shielded_arm_is_caught(
    tmp_path, tiny_run, tiny_policy_dir
):
    """The base arm knocked at step 40, the shielded one (planted) at step 60: the pair is refused from
    the realisations, whatever the observations up to where the arms' actions part."""
    import dataclasses

    from vlashield.config import config_to_dict
    from vlashield.envs.perturbation_base import Schedule
    from vlashield.envs.perturbations import PerturbedEnv, make_variant
    from vlashield.evaluation.closed_loop import PairWorker
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.labels import LabelConfig
    from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig, build_shield, save_shield

    _, run = tiny_run
    policy = load_policy(tiny_policy_dir)
    gate = ShieldGateConfig(delta_high=0.5, delta_low=0.2, exit_steps=2)
    save_shield(build_shield(run, policy, ShieldConfig(gate, ActuatorConfig())), tmp_path / "shield", run)
    worker = PairWorker(
        tiny_policy_dir, str(tmp_path / "shield"), config_to_dict(LabelConfig(timeout_rule="stall"))
    )
    base = worker.base("push", "camera_knock/step40", 3)
    assert base["realisation"]["perturbations"][0]["schedule"]["start"] == 40
    assert worker.run("push", "camera_knock/step40", 3, base)["seed"] == 3  # matched as it is

    envs = worker.envs

    def knocked_later(task: str, variant: str, strength=None) -> PerturbedEnv:
        knock = dataclasses.replace(make_variant(variant, strength, task), schedule=Schedule(start=60))
        return PerturbedEnv(envs(task, variant).env, knock)

    worker.envs = knocked_later
    with pytest.raises(RuntimeError, match="the pair is not matched: the arms' perturbations differ"):
        worker.run("push", "camera_knock/step40", 3, base)
