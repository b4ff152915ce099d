import numpy as np
import pytest
import torch

from vlashield.envs.perturbations import make_variant
from vlashield.policies.tinyvla import TinyVLA, TinyVLAPolicy
from vlashield.rollout import collect as C
from vlashield.rollout.dataset import RolloutDataset
from vlashield.rollout.labels import EpisodeOutcome, FailureType, step_labels
from vlashield.rollout.store import EpisodeStore, StoreError

from .helpers import tiny_vla_config


def small_config(policy, **kw):
    variants = {"nominal": 1, "action_noise/intermittent50": 1, "joint_noise/intermittent": 1}
    return C.CollectConfig(policy=policy, tasks=("button-press",), variants=variants, **kw)


@pytest.fixture(scope="module")
def small(tiny_policy_dir, tmp_path_factory):
    """small_config's collection, made once: copy it (``copied``) before changing it."""
    path = tmp_path_factory.mktemp("small") / "d"
    C.collect(small_config(tiny_policy_dir), path, workers=0)
    return path


def copied(small, tmp_path):
    import shutil

    return shutil.copytree(small, tmp_path / "d")


def snapshot(path):
    ds = RolloutDataset(path, verify=True)
    return {
        e["id"]: {k: ds.episode_steps(e, k) for k in ("act.expert.layer.3", "y", "action")}
        for e in ds.episodes
    }


def test_collects_labelled_episodes_with_activations(small):
    ds = RolloutDataset(small, verify=True)
    assert len(ds.episodes) == 3 and set(ds.sites) == {f"expert.layer.{k}" for k in (1, 2, 3, 5, 6, 7)}
    for e in ds.episodes:
        act = ds.episode_steps(e, "act.expert.layer.5")
        assert act.shape == (e["length"], 32) and act.dtype == np.float16
        new_chunk = ds.episode_steps(e, "new_chunk")
        assert new_chunk[0] and new_chunk.sum() == -(-e["length"] // tiny_vla_config().n_action_steps)
        # activations only change when a new chunk was computed
        changed = np.any(act[1:] != act[:-1], axis=1)
        assert not changed[~new_chunk[1:]].any()
    assert "image.corner" not in ds.shards[0].steps


@pytest.mark.slow
def test_vision_sites_are_captured_and_stored_like_expert_sites(tiny_policy_dir, tmp_path):
    sites = ("expert.layer.5", "vision.layer.0", "vision.out")
    cfg = C.CollectConfig(
        policy=tiny_policy_dir, tasks=("push",), variants={"image_blur/continuous": 1}, sites=sites
    )
    C.collect(cfg, tmp_path / "d", workers=0)
    ds = RolloutDataset(tmp_path / "d", verify=True)  # checksums cover the vision arrays too
    assert set(ds.sites) == set(sites)
    (e,) = ds.episodes
    new_chunk = ds.episode_steps(e, "new_chunk")
    for site in sites:
        act = ds.episode_steps(e, f"act.{site}")
        assert (
            act.shape == (e["length"], ds.sites[site]) and act.dtype == np.float16 and np.isfinite(act).all()
        )
        assert not np.any(act[1:] != act[:-1], axis=1)[~new_chunk[1:]].any()  # one record per chunk


def test_the_vision_preset_names_sites_the_shipped_policy_has():
    from vlashield.policies.factory import load_policy

    sites = load_policy("pretrained").sites
    assert set(C.PRESETS["vision"].sites) <= set(sites) and "vision.out" in C.PRESETS["vision"].sites


def test_labels_agree_with_recomputation(small):
    ds = RolloutDataset(small)
    for e in ds.episodes:
        outcome = EpisodeOutcome(
            e["success"],
            FailureType(e["failure_type"]),
            None if e["t_f"] < 0 else e["t_f"],
            e["t_f_rule"],
            e["behaviour"],
        )
        expected = step_labels(outcome, e["length"], ds.manifest["config"]["labels"]["horizon"])
        for key in ("y", "ttf", "failure_type", "behaviour"):
            np.testing.assert_array_equal(ds.episode_steps(e, key), expected[key])
        schedule = make_variant(e["variant"])
        np.testing.assert_array_equal(
            ds.episode_steps(e, "perturbed"), [schedule.active(t) for t in range(e["length"])]
        )
        assert (e["behaviour"] == "failure") == (not e["success"])


@pytest.mark.slow
def test_resume_after_crash_loses_and_duplicates_nothing(tiny_policy_dir, small, tmp_path, monkeypatch):
    cfg = small_config(tiny_policy_dir)
    calls = {"n": 0}
    real = EpisodeStore._commit

    def crash_on_second(self, rows):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("killed")
        real(self, rows)

    monkeypatch.setattr(EpisodeStore, "_commit", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        C.collect(cfg, tmp_path / "run", workers=0)
    monkeypatch.setattr(EpisodeStore, "_commit", real)
    assert len(RolloutDataset(tmp_path / "run").episodes) == 1
    rows = C.collect(cfg, tmp_path / "run", workers=0)
    assert len(rows) == 2
    ref, run = snapshot(small), snapshot(tmp_path / "run")
    assert ref.keys() == run.keys()
    for key in ref:
        for name in ref[key]:
            np.testing.assert_array_equal(ref[key][name], run[key][name])
    assert C.collect(cfg, tmp_path / "run", workers=0) == []  # nothing left to do


@pytest.mark.slow
def test_other_config_or_policy_refused(tiny_policy_dir, small, tmp_path):
    copied(small, tmp_path)
    with pytest.raises(StoreError, match="different config"):
        C.collect(small_config(tiny_policy_dir, seed=5), tmp_path / "d", workers=0)
    other = tmp_path / "other_policy"
    torch.manual_seed(1)
    TinyVLAPolicy(TinyVLA(tiny_vla_config())).save_pretrained(other)
    with pytest.raises(StoreError, match="another policy"):
        C.collect(small_config(str(other)), tmp_path / "d", workers=0)
    rows = C.collect(small_config(tiny_policy_dir, seed=5), tmp_path / "d", workers=0, append=True)
    assert len(rows) == 3 and len(RolloutDataset(tmp_path / "d").episodes) == 6


def test_tampered_or_truncated_shard_detected(small, tmp_path):
    copied(small, tmp_path)
    shard = tmp_path / "d" / "shards" / "shard-000"
    store = EpisodeStore(shard, C.SHARD_SCHEMA, readonly=True)
    import zarr

    arr = zarr.open_array(str(shard / "steps.zarr" / "act.expert.layer.3"), mode="r+")
    arr[5] = arr[5] + 1
    with pytest.raises(StoreError, match="checksum"):
        RolloutDataset(tmp_path / "d", verify=True)
    arr.resize((store.total_steps - 3, 32))
    with pytest.raises(StoreError, match="corrupt"):
        RolloutDataset(tmp_path / "d")


@pytest.mark.slow
def test_splits_are_episode_level_and_disjoint(tiny_policy_dir, tmp_path):
    cfg = C.CollectConfig(policy=tiny_policy_dir, tasks=("button-press",), variants={"nominal": 6})
    C.collect(cfg, tmp_path / "d", workers=0)
    ds = RolloutDataset(tmp_path / "d")
    splits = ds.split((0.5, 0.25, 0.25), seed=3)
    ids = [set(splits[k]) for k in ("train", "val", "test")]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert set().union(*ids) == {e["id"] for e in ds.episodes}
    assert [len(x) for x in ids] == [2, 2, 2]  # fractions honoured within the task
    assert RolloutDataset(tmp_path / "d").splits() == splits  # stored in the dataset
    with pytest.raises(ValueError, match="fractions"):
        ds.split((0.5, 0.5, 0.5))


def test_bad_collect_configs(tiny_policy_dir):
    with pytest.raises(ValueError, match="unknown variants"):
        C.collect(C.CollectConfig(policy=tiny_policy_dir, variants={"tornado": 1}), "/nonexistent", workers=0)
    with pytest.raises(ValueError, match="unknown task"):
        C.CollectConfig(tasks=("nope",)).validate()


@pytest.mark.slow
def test_write_error_fails_loudly_and_keeps_committed_episodes(tiny_policy_dir, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    from vlashield.rollout import store as S

    cfg = small_config(tiny_policy_dir)
    calls = {"n": 0}
    real = pq.write_table

    def disk_full_on_second(table, where, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        real(table, where, **kw)

    monkeypatch.setattr(S.pq, "write_table", disk_full_on_second)
    with pytest.raises(OSError, match="No space left"):
        C.collect(cfg, tmp_path / "d", workers=0)
    monkeypatch.setattr(S.pq, "write_table", real)
    assert len(RolloutDataset(tmp_path / "d", verify=True).episodes) == 1
    assert len(C.collect(cfg, tmp_path / "d", workers=0)) == 2


@pytest.mark.slow
def test_kill_9_mid_collection_then_same_command_resumes(tiny_policy_dir, small, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from vlashield.config import save_config

    cfg = small_config(tiny_policy_dir)
    save_config(cfg, tmp_path / "collect.yaml")
    out = tmp_path / "d"
    cmd = [
        sys.executable,
        "-m",
        "vlashield.cli.main",
        "collect",
        "--config",
        str(tmp_path / "collect.yaml"),
        "--out",
        str(out),
        "--workers",
        "0",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    table = out / "shards" / "shard-000" / "episodes.parquet"
    deadline = time.time() + 120
    while not table.exists() and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 1 <= len(RolloutDataset(out).episodes) < 3
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ref, run = snapshot(small), snapshot(out)
    assert ref.keys() == run.keys()
    for key in ref:
        np.testing.assert_array_equal(ref[key]["act.expert.layer.3"], run[key]["act.expert.layer.3"])
