"""SmolVLA through LeRobot, on a tiny SmolVLA built offline with random weights.

Tests marked ``lerobot`` need ``vla-shield[lerobot]`` (``make test-integration`` installs it into its own
environment and runs them); the others check the import guard and run everywhere.
"""

import numpy as np
import pytest
import torch

lerobot = pytest.mark.lerobot


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    from vlashield.policies.smolvla import build_tiny_smolvla

    return build_tiny_smolvla(tmp_path_factory.mktemp("smolvla") / "tiny")


@pytest.fixture(scope="module")
def policy(tiny_dir):
    from vlashield.policies.factory import load_policy

    torch.set_num_threads(1)
    return load_policy(f"smolvla:{tiny_dir}")


def observation(seed=0, size=64):
    rng = np.random.default_rng(seed)
    return {
        "images": {
            c: rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for c in ("corner", "gripperPOV")
        },
        "state": np.array([0.0, 0.6, 0.2, 0.5], np.float32),
        "instruction": "push the puck to the goal",
    }


def count_firings(policy, points, work):
    """How often each hook point's module runs during ``work()``."""
    counts, handles = dict.fromkeys(points, 0), []
    for point in points:
        module = policy.model.get_submodule(point)

        def bump(*_, point=point):
            counts[point] += 1

        handles.append(module.register_forward_pre_hook(bump))
    try:
        work()
    finally:
        for handle in handles:
            handle.remove()
    return counts


def test_missing_or_unsupported_lerobot_says_what_to_install(monkeypatch):
    from importlib import metadata

    from vlashield.policies.smolvla import imports

    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(imports.metadata, "version", missing)
    with pytest.raises(
        ImportError, match=r"not installed: install it with `pip install 'vla-shield\[lerobot\]'"
    ):
        imports.require_lerobot()
    monkeypatch.setattr(imports.metadata, "version", lambda name: "0.3.3")
    with pytest.raises(
        ImportError, match=r"lerobot 0.3.3 is not supported \(vla-shield needs lerobot<0.7,>=0.4.4"
    ):
        imports.require_lerobot()


@lerobot
def test_every_site_fires_as_documented_and_reads_have_the_documented_shapes(policy):
    from vlashield.policies import SitePolicy

    cfg = policy.lerobot_config
    assert isinstance(policy, SitePolicy)
    assert policy.observation.cameras == ("corner", "gripperPOV") and policy.observation.image_size == 64
    expected = {"vision": len(policy.observation.cameras), "text": 1, "expert": cfg.num_steps}
    points = {name: (spec.read.module, spec.write.module) for name, spec in policy.sites.items()}
    for n in (1, 3):
        counts = count_firings(
            policy,
            {p for pair in points.values() for p in pair},
            lambda n=n: policy.predict_action_chunk(observation(), num_samples=n),
        )
        for name, (read, write) in points.items():
            assert counts[read] == counts[write] == expected[name.split(".")[0]], name
        with policy.read(list(policy.sites)) as capture:
            policy.predict_action_chunk(observation(), num_samples=n)
        for name, record in capture.latest().items():
            spec = policy.sites[name]
            rows = n if spec.per_denoise_step else 1  # candidates share the prefix
            assert record.shape == (rows, spec.width) and record.dtype == torch.float32, name
    assert {f"expert.layer.{k}" for k in range(4)} | {"vision.out", "text.layer.3"} <= set(policy.sites)


@lerobot
def test_smolvla_meets_the_protocol_without_a_decoder_and_a_correction_through_it_is_refused(policy):
    """The runtime protocol check reads every member: a policy without a ChunkDecoder passes it (the
    member says None), and what needs the decoder refuses by name, before any work."""
    from vlashield.policies import SitePolicy
    from vlashield.recovery.corrections import BehaviourConfig, train_correction

    assert isinstance(policy, SitePolicy) and policy.decoder is None
    with pytest.raises(NotImplementedError, match="the smolvla policy was made without a ChunkDecoder"):
        policy.encode(observation())
    cfg = BehaviourConfig(site=policy.capture_sites[-1])
    with pytest.raises(NotImplementedError, match="the smolvla policy was made without a ChunkDecoder"):
        train_correction(None, policy, cfg)  # refused before the data is read


@lerobot
def test_candidates_share_one_prefix_and_match_lerobots_own_sampling(policy):
    obs = observation()
    policy.reset(4)
    noise = policy.noise(1)
    ours = policy.predict_action_chunk(obs, noise=noise.clone())[0]
    batch = policy._batch(obs)
    theirs = policy.postprocessor(policy.model.predict_action_chunk(batch, noise=noise.clone()))[0]
    np.testing.assert_array_equal(ours, theirs.double().numpy())
    chunks = policy.predict_action_chunk(obs, num_samples=3)
    assert chunks.shape == (3, *policy.chunk_shape)
    np.testing.assert_allclose(chunks[0], ours, atol=1e-5)
    assert np.abs(chunks[1] - chunks[0]).max() > 1e-4
    with pytest.raises(ValueError, match="noise must be"):
        policy.predict_action_chunk(obs, noise=torch.zeros(1, *policy.chunk_shape))  # not max_action_dim wide


@lerobot
def test_zero_write_is_bit_identical_and_an_expert_write_acts_until_its_handle_closes(policy):
    obs = observation(1)

    def chunk():
        policy.reset(7)
        return policy.predict_action_chunk(obs)[0]

    base = chunk()
    for name, spec in policy.sites.items():
        with policy.write(name, torch.zeros(spec.width)):
            np.testing.assert_array_equal(chunk(), base, err_msg=name)
    site = policy.capture_sites[-1]
    with policy.write(site, torch.full((policy.sites[site].width,), 0.5)):
        assert np.abs(chunk() - base).max() > 1e-3
    np.testing.assert_array_equal(chunk(), base)


@lerobot
def test_queue_state_and_flush_follow_the_protocol(policy):
    obs = observation(2)
    policy.reset(11)
    first = policy.select_action(obs)
    state = policy.get_state()
    rest = [policy.select_action(obs) for _ in range(5)]
    policy.set_state(state)
    np.testing.assert_array_equal([policy.select_action(obs) for _ in range(5)], rest)
    assert first.shape == (4,) and policy.n_action_steps == 4
    policy.flush()
    assert policy.queued == 0


@lerobot
def test_bad_inputs_and_folders_are_named(policy, tiny_dir, tmp_path):
    from vlashield.policies.factory import load_policy
    from vlashield.policies.smolvla import SmolVLAAdapter

    obs = observation()
    del obs["images"]["gripperPOV"]
    with pytest.raises(KeyError, match="gripperPOV"):
        policy.predict_action_chunk(obs)
    with pytest.raises(ValueError, match=r"expected \(64, 64, 3\) uint8"):
        policy.predict_action_chunk(observation(size=32))
    obs = observation()
    obs["state"] = np.array([np.nan, 0, 0, 0], np.float32)
    with pytest.raises(ValueError, match="finite"):
        policy.predict_action_chunk(obs)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=r"missing .*policy_preprocessor\.json"):
        SmolVLAAdapter.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_policy(f"smolvla:{tmp_path / 'nowhere'}")
    assert load_policy(f"smolvla:{tiny_dir}").fingerprint() == policy.fingerprint()


@pytest.fixture(scope="module")
def trained_spec(tmp_path_factory):
    """A tiny SmolVLA behaviour-cloned on 12 scripted button-press demonstrations (it succeeds on some
    episodes and fails others, so every stage has both); its ``smolvla:PATH`` spec."""
    from vlashield.cli.main import main
    from vlashield.training.smolvla import SmolVLATrainConfig, train_smolvla

    root = tmp_path_factory.mktemp("smolvla_trained")
    demos = root / "demos"
    record = ["demos", "record", "--out", str(demos), "--tasks", "button-press", "--episodes", "12"]
    assert main([*record, "--cameras", "corner,gripperPOV", "--image-size", "64"]) == 0
    losses: list[float] = []
    cfg = SmolVLATrainConfig(data=(str(demos),), steps=600, warmup_steps=0, normalise=False, threads=1)
    final = train_smolvla(cfg, root / "run", progress=lambda step, loss: losses.append(loss))
    assert losses[-1] < 0.2 * losses[0]  # the smoothed loss, from the first step's
    return f"smolvla:{final}"


@lerobot
def test_the_pipeline_commands_run_on_smolvla(trained_spec, tmp_path):
    import json

    from vlashield.cli.main import main
    from vlashield.config import save_config
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.collect import CollectConfig
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig

    data, run, shield, out = (str(tmp_path / name) for name in ("data", "run", "shield", "eval"))
    variants = {"nominal": 4, "action_noise/continuous": 4, "joint_noise/continuous": 4}
    save_config(
        CollectConfig(policy=trained_spec, tasks=("button-press",), variants=variants, seed=2_000_000),
        tmp_path / "collect.yaml",
    )
    assert main(["collect", "--config", str(tmp_path / "collect.yaml"), "--out", data, "--workers", "0"]) == 0
    dataset = RolloutDataset(data)
    policy = load_policy(trained_spec)
    assert dataset.manifest["policy_fingerprint"] == policy.fingerprint()
    assert dataset.sites == {s: policy.sites[s].width for s in policy.capture_sites}
    outcomes = [e["success"] for e in dataset.episodes]
    assert len(outcomes) == 12 and 0 < sum(outcomes) < 12  # both kinds, from one policy
    assert main(["dataset", "split", data, "--fractions", "0.5,0.25,0.25"]) == 0
    assert main(["probe", data, "--out", run]) == 0
    assert main(["train-risk", data, "--out", run, "--epochs", "2"]) == 0
    assert main(["fit-subspace", data, "--run", run]) == 0
    assert main(["train-flow", data, "--run", run, "--target", "conceptor", "--epochs", "2"]) == 0
    gate = ShieldGateConfig(delta_high=0.5, delta_low=0.3)
    save_config(ShieldConfig(gate, ActuatorConfig(actuators=("residual",))), tmp_path / "shield.yaml")
    make = ["make-shield", "--run", run, "--config", str(tmp_path / "shield.yaml"), "--policy", trained_spec]
    assert main([*make, "--out", shield]) == 0
    evaluate = ["evaluate", "--shield", shield, "--policy", trained_spec, "--tasks", "button-press"]
    evaluate += ["--families", "nominal,action_noise", "--episodes", "2", "--workers", "0", "--out", out]
    assert main(evaluate) == 0
    report = json.loads((tmp_path / "eval" / "closed_loop.json").read_text())
    rows = {(r["task"], r["perturbation"]): r for r in report["rows"]}
    assert rows[("all", "nominal")]["n"] == 2 and rows[("all", "action_noise")]["n"] == 2
    assert all(0.0 <= r["shield_sr"] <= 1.0 and 0.0 <= r["base_sr"] <= 1.0 for r in rows.values())


@lerobot
def test_smolvla_training_resumes_after_a_kill_as_if_never_stopped(tmp_path, monkeypatch):
    """`policy train --kind smolvla`'s trainer: killed after its step-2 checkpoint and rerun, it ends with
    the weights of an uninterrupted run (the policy folder is built once, from the demonstrations); the
    policies kept along the way (``keep_every``) are loadable folders of their own, the last the final."""
    from safetensors.torch import load_file

    from vlashield.cli.main import main
    from vlashield.policies.factory import load_policy
    from vlashield.training.smolvla import SmolVLATrainConfig, train_smolvla

    from .helpers import train_killed_then_resumed

    demos = tmp_path / "demos"
    record = ["demos", "record", "--out", str(demos), "--tasks", "button-press", "--episodes", "1"]
    assert main([*record, "--cameras", "corner,gripperPOV", "--image-size", "32"]) == 0
    cfg = SmolVLATrainConfig(
        data=(str(demos),), steps=4, batch_size=4, checkpoint_every=2, keep_every=2, threads=1
    )
    straight = train_smolvla(cfg, tmp_path / "straight")
    resumed = train_killed_then_resumed(monkeypatch, lambda: train_smolvla(cfg, tmp_path / "resumed"), 2)
    kept = tmp_path / "resumed" / "step_000004"
    a, b, c = (load_file(str(folder / "model.safetensors")) for folder in (straight, resumed, kept))
    assert a.keys() == b.keys() == c.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
        torch.testing.assert_close(c[key], b[key], rtol=0, atol=0)
    assert (tmp_path / "resumed" / "step_000002" / "vlm").is_dir()
    assert load_policy(f"smolvla:{tmp_path / 'resumed' / 'step_000002'}").chunk_shape[1] == 4


@lerobot
def test_an_offline_built_checkpoint_loads_after_it_moved(tmp_path):
    """The checkpoint names its VLM folder by absolute path; moved (as a shipped one is), it follows its
    own ``vlm/`` and computes the same chunks."""
    import shutil

    from vlashield.policies.factory import load_policy
    from vlashield.policies.smolvla import build_tiny_smolvla

    built = build_tiny_smolvla(tmp_path / "built")
    before = load_policy(f"smolvla:{built}")
    before.reset(3)
    chunk = before.predict_action_chunk(observation())
    shutil.move(built, tmp_path / "moved")
    after = load_policy(f"smolvla:{tmp_path / 'moved'}")
    after.reset(3)
    np.testing.assert_array_equal(after.predict_action_chunk(observation()), chunk)
    assert after.lerobot_config.vlm_model_name == str((tmp_path / "moved" / "vlm").resolve())


@lerobot
def test_a_checkpoint_declares_its_action_space_and_one_without_is_generic(tmp_path):
    """The folder's ``vlashield.json`` names the space (written by save_pretrained); a checkpoint without
    it (a hub one) is generic rather than guessed from its action size; a declared space of another
    size is refused."""
    import json

    from vlashield.envs.actions import METAWORLD_ACTIONS
    from vlashield.policies.smolvla import SmolVLAAdapter, build_tiny_smolvla

    built = build_tiny_smolvla(tmp_path / "built")
    assert json.loads((built / "vlashield.json").read_text()) == {"action_space": "metaworld"}
    assert SmolVLAAdapter.from_pretrained(built).action_space == METAWORLD_ACTIONS
    (built / "vlashield.json").unlink()
    assert SmolVLAAdapter.from_pretrained(built).action_space.name == "generic"
    with pytest.raises(ValueError, match="the libero action space has 7-d actions, not 4-d"):
        SmolVLAAdapter.from_pretrained(built, action_space="libero")


@lerobot
def test_the_shipped_libero_smolvla_loads_by_name_and_is_refused_on_meta_world():
    """``smolvla-libero``: the package's own LIBERO policy (LeRobot's image / image2 features for agentview
    and the wrist, 8-d state, 7-d LIBERO actions), a newcomer's LIBERO policy without training; on a
    Meta-World task it is refused."""
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.episode import observed_env

    policy = load_policy("smolvla-libero")
    assert (
        policy.observation.cameras == ("agentview", "robot0_eye_in_hand")
        and policy.action_space.name == "libero"
    )
    assert (policy.state_dim, policy.chunk_shape[1]) == (8, 7)
    policy.reset(0)
    black = np.zeros((policy.image_size, policy.image_size, 3), np.uint8)
    obs = {"images": dict.fromkeys(policy.observation.cameras, black), "state": np.zeros(8, np.float32),
           "instruction": "put the bowl on the plate", "task": "libero_goal/1"}  # fmt: skip
    assert policy.select_action(obs).shape == (7,)
    with pytest.raises(ValueError, match="acts in libero actions, and push is a metaworld task"):
        observed_env("push", policy)
