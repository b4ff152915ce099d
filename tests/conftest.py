"""Session fixtures: a tiny TinyVLA and a tiny Phase 1 run shared by the tests, and environments that
close after each test. Plain helpers live in :mod:`tests.helpers`."""

import pytest

import vlashield.envs as E
from vlashield.policies.tinyvla import TinyVLA, TinyVLAPolicy

from .helpers import tiny_vla_config


def pytest_configure(config):
    """One torch thread, as every worker process of vla-shield runs: a batched and a single chunk then
    agree bit for bit whichever test a process ran first (xdist gives each worker its own order)."""
    import torch

    torch.set_num_threads(1)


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
