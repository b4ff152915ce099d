import numpy as np
import pytest

import vlashield.envs as E
from vlashield.policies.tinyvla import TinyVLA, TinyVLAConfig, TinyVLAPolicy


def tiny_vla_config() -> TinyVLAConfig:
    """A TinyVLA small enough for tests: same structure (8 expert layers, 6 capture sites), tiny widths."""
    return TinyVLAConfig(
        width=32,
        expert_width=32,
        heads=2,
        vision_channels=(8, 16, 32),
        expert_layers=8,
        capture_layers=(1, 2, 3, 5, 6, 7),
        num_steps=3,
        vlm_layers=1,
        vision_layers=1,
    )


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory):
    """A randomly initialised tiny TinyVLA saved as a policy folder; returns its path as a string."""
    import torch

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("policy") / "tiny"
    TinyVLAPolicy(TinyVLA(tiny_vla_config())).save_pretrained(path)
    return str(path)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, tiny_policy_dir):
    """A Phase 1/2 run of the tiny policy: 4 collected action-noise episodes of push (it fails them all,
    so conceptors are written by hand), a 1-epoch risk head, a corrector at expert.layer.5 and 1-epoch
    flows of every role, and a gate setting in metrics.json. Returns (dataset, run); copy ``run``
    before changing it."""
    import json

    from vlashield.correction.conceptors import Conceptor
    from vlashield.correction.configuration_correction import CorrectionConfig
    from vlashield.correction.corrector import Corrector
    from vlashield.correction.phase2 import run_train_flow
    from vlashield.correction.subspace import PCASubspace
    from vlashield.correction.training import FlowConfig
    from vlashield.policies.factory import load_policy
    from vlashield.risk.data import load_split
    from vlashield.risk.model import RiskHeadConfig
    from vlashield.risk.phase1 import run_train
    from vlashield.risk.training import RiskTrainConfig
    from vlashield.rollout.collect import CollectConfig, collect
    from vlashield.rollout.dataset import RolloutDataset

    root = tmp_path_factory.mktemp("tiny_run")
    cfg = CollectConfig(policy=tiny_policy_dir, tasks=("push",), variants={"action_noise/continuous": 4})
    collect(cfg, root / "data", workers=0)
    ds = RolloutDataset(root / "data")
    ds.split((0.5, 0.25, 0.25))
    run = root / "run"
    run_train(
        ds, run, RiskTrainConfig(head=RiskHeadConfig(window=4, channels=16, z_dim=16, heads=2), max_epochs=1)
    )
    train = load_split(ds, "train")
    site = "expert.layer.5"
    sub = PCASubspace(4).fit(train.acts[site])
    a = sub.project(train.acts[site])
    types = sorted({e["failure_type"] for e in ds.episodes})
    conceptors = {"success": Conceptor(2.0).fit(a[: len(a) // 2]).C_}
    conceptors |= {f"type.{t}": Conceptor(2.0).fit(a[len(a) // 2 :]).C_ for t in types}
    policy = load_policy(tiny_policy_dir)
    Corrector(
        CorrectionConfig(n_components=4), site, policy.fingerprint(), sub, 2.0, conceptors
    ).save_pretrained(run / "corrector")
    run_train_flow(ds, run, FlowConfig(hidden=16, layers=1, max_epochs=1))
    gate = {"delta_high": 0.5, "delta_low": 0.2, "exit_steps": 1}
    metrics = json.loads((run / "metrics.json").read_text())
    (run / "metrics.json").write_text(json.dumps(metrics | {"gate_chosen_on_val": {"val": gate}}))
    return ds, run


@pytest.fixture
def make_env():
    """Factory for small, closed-after-test environments: make_env(task, variant=None, **cfg)."""
    made = []

    def factory(task="push", variant=None, strength=None, **cfg):
        cfg.setdefault("image_size", 48)
        env = E.MetaWorldTaskEnv(E.EnvConfig(task=task, **cfg))
        made.append(env)
        return E.PerturbedEnv(env, E.make_variant(variant or "nominal", strength))

    yield factory
    for env in made:
        env.close()


def rendered(obs):
    """The observation with its lazily rendered images materialised (safe to keep past the next step)."""
    return {**obs, "images": dict(obs["images"])}


def rollout_actions(env, seed, actions):
    """Apply a fixed action sequence; returns the last obs and per-step (obs, info), images rendered."""
    obs, _ = env.reset(seed)
    out = []
    for a in actions:
        obs, _, _, _, info = env.step(np.asarray(a, dtype=np.float64))
        out.append((rendered(obs), info))
    return rendered(obs), out


def write_synthetic_rollouts(
    path, n_episodes=60, sites=("expert.layer.1", "expert.layer.5"), width=12, seed=0, first_seed=0
):
    """A split rollout dataset with planted signal and no simulation: failed episodes' activations drift
    along one direction from t_f - 40 on (stronger in the later site), so risk is learnable but noisy."""
    import json

    from vlashield.config import config_to_dict
    from vlashield.rollout.collect import DATASET_SCHEMA, SHARD_SCHEMA, CollectConfig
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.rollout.labels import EpisodeOutcome, FailureType, step_labels
    from vlashield.rollout.store import EpisodeStore

    rng = np.random.default_rng(seed)
    cfg = config_to_dict(CollectConfig(tasks=("push",)))
    store = EpisodeStore(path / "shards" / "shard-000", SHARD_SCHEMA, cfg)
    direction = rng.normal(size=width)
    for i in range(n_episodes):
        failed = i % 2 == 1
        ftype = (FailureType.STALL, FailureType.DROP)[(i // 2) % 2] if failed else FailureType.NONE
        length = 120 if failed else int(rng.integers(50, 90))
        t_f = int(rng.integers(60, 110)) if failed else None
        outcome = EpisodeOutcome(
            not failed, ftype, t_f, "drop" if failed else "none", "failure" if failed else "success"
        )
        labels = step_labels(outcome, length, horizon=30)
        t = np.arange(length)
        drift = np.clip((t - (t_f - 40)) / 40, 0, 1.5) if failed else np.zeros(length)
        if ftype is FailureType.DROP:
            drift = drift * 1.3
        steps = {
            f"act.{s}": (rng.normal(size=(length, width)) + (k + 1) * drift[:, None] * direction).astype(
                np.float16
            )
            for k, s in enumerate(sites)
        }
        steps |= {"step": t.astype(np.int32), **labels}
        row = {
            "task": "push",
            "variant": "nominal",
            "family": "nominal",
            "seed": first_seed + i,
            "instruction": "push",
            "success": not failed,
            "failure_type": ftype.value,
            "t_f": -1 if t_f is None else t_f,
            "t_f_rule": "synthetic",
            "behaviour": outcome.behaviour,
            "length": length,
        }
        store.append(steps, row)
    manifest = {
        "schema": DATASET_SCHEMA,
        "version": 1,
        "config": cfg,
        "policy_fingerprint": "synthetic00000000",
        "sites": {s: width for s in sites},
    }
    (path / "dataset.json").write_text(json.dumps(manifest))
    ds = RolloutDataset(path)
    ds.split((0.5, 0.25, 0.25), seed=0)
    return ds


def build_wheel(dest):
    """Build the project's wheel (no dependencies, no isolated build env) into ``dest``; its path."""
    import subprocess
    import sys
    from pathlib import Path

    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(dest),
        ".",
    ]
    subprocess.run(cmd, check=True, cwd=Path(__file__).parents[1])
    (wheel,) = Path(dest).glob("vla_shield-*.whl")
    return wheel
