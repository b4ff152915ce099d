import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from vlashield.envs.metaworld_env import EnvConfig
from vlashield.rollout.store import EpisodeStore, StoreError
from vlashield.training.demos import RecordConfig, record_demos

SMALL = RecordConfig(tasks=("button-press",), episodes_per_task=3, env=EnvConfig(image_size=32))


def contents(path):
    rows = pq.read_table(Path(path) / "episodes.parquet").to_pylist()
    steps = zarr.open_group(str(Path(path) / "steps.zarr"), mode="r")
    return [(r["task"], r["seed"], r["kept"]) for r in rows], {k: a[:] for k, a in steps.arrays()}


def test_demos_schema_readable_without_vlashield(tmp_path):
    record_demos(SMALL, tmp_path / "d")
    rows, steps = contents(tmp_path / "d")
    assert [r[2] for r in rows].count(True) == 3
    n = sum(r["stop"] - r["start"] for r in pq.read_table(tmp_path / "d" / "episodes.parquet").to_pylist())
    assert steps["image.corner"].shape == (n, 32, 32, 3) and steps["image.corner"].dtype == np.uint8
    assert steps["state"].shape == (n, 4) and steps["action"].shape == (n, 4)
    assert np.abs(steps["action"]).max() <= 1.0
    row = pq.read_table(tmp_path / "d" / "episodes.parquet").to_pylist()[0]
    assert row["instruction"] and row["task"] == "button-press"

    # `demos info --out`: the summary with the recording's config and the code version
    import json

    from vlashield.cli.main import main

    assert main(["demos", "info", str(tmp_path / "d"), "--out", str(tmp_path / "info.json")]) == 0
    info = json.loads((tmp_path / "info.json").read_text())
    assert info["per_task"]["button-press"]["kept"] == 3 and info["config"]["episodes_per_task"] == 3
    assert 0 < info["per_task"]["button-press"]["expert_success_rate"] <= 1 and "commit" in info["code"]


def test_dart_noise_keeps_clean_labels(tmp_path):
    cfg = RecordConfig(
        tasks=("button-press",), episodes_per_task=1, action_noise=0.3, env=EnvConfig(image_size=32)
    )
    store = record_demos(cfg, tmp_path / "d")
    action = store.episode_steps(0, "action")
    executed = store.episode_steps(0, "executed_action")
    assert not np.allclose(action, executed)
    assert np.abs(executed - action).std() > 0.1


@pytest.mark.slow
def test_resume_after_crash_between_write_and_commit(tmp_path, monkeypatch):
    reference = contents(record_demos(SMALL, tmp_path / "ref").path)
    calls = {"n": 0}
    real_commit = EpisodeStore._commit

    def crash_on_second(self, rows):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("killed")  # arrays of episode 2 are written, its row is not
        real_commit(self, rows)

    monkeypatch.setattr(EpisodeStore, "_commit", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        record_demos(SMALL, tmp_path / "run")
    monkeypatch.setattr(EpisodeStore, "_commit", real_commit)
    assert len(contents(tmp_path / "run")[0]) == 1
    record_demos(SMALL, tmp_path / "run")
    rows, steps = contents(tmp_path / "run")
    assert rows == reference[0]
    for key, value in reference[1].items():
        np.testing.assert_array_equal(steps[key], value)


@pytest.mark.slow
def test_kill_9_and_rerun_same_command(tmp_path):
    out = tmp_path / "demos"
    cmd = [
        sys.executable,
        "-m",
        "vlashield.cli.main",
        "demos",
        "record",
        "--out",
        str(out),
        "--tasks",
        "button-press",
        "--episodes",
        "4",
        "--image-size",
        "32",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "episodes.parquet").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows, steps = contents(out)
    seeds = [r[1] for r in rows]
    assert len(seeds) == len(set(seeds)) and [r[2] for r in rows].count(True) == 4
    table = pq.read_table(out / "episodes.parquet").to_pylist()
    assert steps["state"].shape[0] == table[-1]["stop"]
    ref = contents(
        record_demos(
            RecordConfig(tasks=("button-press",), episodes_per_task=4, env=EnvConfig(image_size=32)),
            tmp_path / "ref",
        ).path
    )
    assert rows == ref[0]
    np.testing.assert_array_equal(steps["image.corner"], ref[1]["image.corner"])


def test_other_config_refused_unless_appending(tmp_path):
    record_demos(SMALL, tmp_path / "d")
    other = RecordConfig(
        tasks=("button-press",), episodes_per_task=3, action_noise=0.1, env=EnvConfig(image_size=32)
    )
    with pytest.raises(StoreError, match="different config"):
        record_demos(other, tmp_path / "d")
    assert len(record_demos(other, tmp_path / "d", allow_config_change=True).episodes) >= 3


def test_corrupt_or_truncated_store_detected(tmp_path):
    record_demos(SMALL, tmp_path / "d")
    cfg = EpisodeStore(tmp_path / "d", "vlashield.demos", {}, allow_config_change=True)
    arr = cfg.steps["state"]
    arr.resize((arr.shape[0] - 5, 4))
    with pytest.raises(StoreError, match="corrupt"):
        EpisodeStore(tmp_path / "d", "vlashield.demos", {}, allow_config_change=True)
    (tmp_path / "d" / "episodes.parquet").write_bytes(b"not a parquet file")
    with pytest.raises(StoreError, match="corrupt or truncated"):
        EpisodeStore(tmp_path / "d", "vlashield.demos", {}, allow_config_change=True)
    with pytest.raises(StoreError, match="schema"):
        EpisodeStore(tmp_path / "d", "vlashield.rollouts", {})


def test_store_rejects_mismatched_steps(tmp_path):
    store = EpisodeStore(tmp_path / "s", "test", {})
    store.append({"a": np.zeros((3, 2), np.float32)}, {"name": "x"})
    with pytest.raises(ValueError, match="equal length"):
        store.append({"a": np.zeros((3, 2), np.float32), "b": np.zeros(2)}, {"name": "y"})
    with pytest.raises(ValueError, match="store has"):
        store.append({"a": np.zeros((3, 5), np.float32)}, {"name": "y"})


def test_atomic_writes_get_the_usual_permissions_and_leave_no_temporary_file(tmp_path):
    import os
    import stat

    import torch
    from safetensors.torch import load_file

    from vlashield.config import save_tensors
    from vlashield.io import atomic_write_text

    umask = os.umask(0)
    os.umask(umask)
    atomic_write_text(tmp_path / "a.json", "{}")
    save_tensors(tmp_path / "w.safetensors", {"x": torch.arange(6.0).reshape(2, 3).t()})  # not contiguous
    for name in ("a.json", "w.safetensors"):  # not mkstemp's or safetensors' owner-only 0600
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "w.safetensors"]
    assert torch.equal(load_file(str(tmp_path / "w.safetensors"))["x"], torch.arange(6.0).reshape(2, 3).t())


def test_a_resumed_benchmark_keeps_the_wall_time_of_its_first_complete_run(tmp_path):
    from vlashield.io import wall_times, write_json

    result = tmp_path / "result.json"
    assert wall_times(result, 5.0, fresh=False)["wall_s_first_complete"] is None  # resumed, no record yet
    first = wall_times(result, 1440.04, fresh=True)
    assert first == {"wall_s": 1440.0, "resumed": False, "wall_s_first_complete": 1440.0}
    write_json(result, {"figure": 1} | first)
    again = wall_times(result, 0.5, fresh=False)  # a resume or a summary: its own seconds, the first kept
    assert again == {"wall_s": 0.5, "resumed": True, "wall_s_first_complete": 1440.0}


def test_a_result_names_the_code_it_was_measured_with():
    from vlashield.io import code_version

    code = code_version()
    assert code["version"] and (code["commit"] is None or len(code["commit"]) == 40)
    assert (code["dirty"] is None) == (code["commit"] is None)
