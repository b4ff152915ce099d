import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from vlashield.policies import HookedPolicy, HookPoint, SitePolicy, SiteSpec
from vlashield.policies.tinyvla import TinyVLA, TinyVLAPolicy

from .helpers import tiny_vla_config


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLA(tiny_vla_config()))


def observation(seed=0):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 255, (96, 96, 3), dtype=np.uint8) for c in ("corner", "gripperPOV")}
    return {
        "images": images,
        "state": np.array([0.0, 0.6, 0.2, 0.5], np.float32),
        "instruction": "push the puck to the goal",
    }


def test_tinyvla_is_a_site_policy(policy):
    assert isinstance(policy, SitePolicy)
    names = set(policy.sites)
    assert {"vision.layer.0", "vision.out", "text.layer.0", "expert.layer.0", "expert.layer.7"} <= names
    assert len(policy.capture_sites) == 6


def test_hooks_fire_once_per_denoising_step(policy):
    with policy.read(["expert.layer.2", "vision.out"], step="mean") as cap:
        policy.predict_action_chunk(observation())
        assert len(cap._pending) == 0  # finished into a record
    fired = {}
    handle = policy.model.expert.layers[2].register_forward_hook(
        lambda *a: fired.update(n=fired.get("n", 0) + 1)
    )
    try:
        policy.predict_action_chunk(observation())
    finally:
        handle.remove()
    assert fired["n"] == policy.config.num_steps
    assert cap.latest()["expert.layer.2"].shape == (1, 32) and len(cap.records) == 1


def test_read_step_selects_one_firing(policy):
    with policy.read(["expert.layer.5"], step=0) as first, policy.read(["expert.layer.5"], step=-1) as last:
        policy.reset(1)
        policy.predict_action_chunk(observation())
    with policy.read(["expert.layer.5"], step="mean") as mean:
        policy.reset(1)
        policy.predict_action_chunk(observation())
    a, b, m = (c.latest()["expert.layer.5"] for c in (first, last, mean))
    assert not torch.allclose(a, b)
    assert not torch.allclose(m, a) and not torch.allclose(m, b)


@pytest.mark.parametrize("site", ["expert.layer.3", "vision.layer.0", "vision.out"])
def test_zero_delta_is_bit_identical_and_nonzero_changes_actions(policy, site):
    """At expert and vision sites alike (the vision encoder's own layers and the visual tokens)."""
    width = policy.sites[site].width
    policy.reset(3)
    with policy.read([site]) as capture:
        base = policy.predict_action_chunk(observation())[0]
    read = capture.latest()[site]
    assert read.shape == (1, width) and torch.isfinite(read).all()
    with policy.write(site, torch.zeros(width)):
        policy.reset(3)
        same = policy.predict_action_chunk(observation())[0]
    np.testing.assert_array_equal(base, same)
    # (a constant vector would be invisible: every LayerNorm downstream subtracts the feature mean)
    with policy.write(site, torch.randn(width, generator=torch.Generator().manual_seed(0))):
        policy.reset(3)
        moved = policy.predict_action_chunk(observation())[0]
    assert np.abs(moved - base).max() > 1e-4
    policy.reset(3)
    np.testing.assert_array_equal(policy.predict_action_chunk(observation())[0], base)  # hook removed


def test_write_at_chosen_steps_and_callable(policy):
    seen = []

    def delta(h, step):
        seen.append(step)
        return torch.zeros_like(h)

    with policy.write("expert.layer.4", delta, steps=[0, 2]):
        policy.predict_action_chunk(observation())
    assert seen == [0, 2]
    with pytest.raises(ValueError, match="width"):
        with policy.write("expert.layer.4", torch.zeros(7)):
            pass


def test_handles_removed_after_exception(policy):
    layer = policy.model.expert.layers[1]
    before = (len(layer._forward_hooks), len(layer._forward_pre_hooks))
    with pytest.raises(RuntimeError, match="boom"):
        with policy.read(["expert.layer.1"]), policy.write("expert.layer.1", torch.ones(32)):
            raise RuntimeError("boom")
    assert (len(layer._forward_hooks), len(layer._forward_pre_hooks)) == before


def test_unknown_site_lists_valid_ones(policy):
    with pytest.raises(KeyError, match=r"valid sites: vision\.layer\.0"):
        with policy.read(["expert.layer.99"]):
            pass


@pytest.mark.parametrize("step", ["mean", 0, -1])
def test_stable_sites_read_by_reference_match_the_copied_reads(policy, step):
    sites = ["expert.layer.2", "vision.out", "text.layer.0"]
    assert all(policy.hooks.sites[s].stable for s in sites)  # TinyVLA never edits a tensor in place
    reads = []
    for stable in (True, False):
        policy.hooks.sites = {n: dataclasses.replace(v, stable=stable) for n, v in policy.sites.items()}
        try:
            with policy.read(sites, step=step) as cap:
                policy.reset(3)
                policy.predict_action_chunk(observation(), num_samples=2)
        finally:
            policy.hooks.sites = {n: dataclasses.replace(v, stable=True) for n, v in policy.sites.items()}
        reads.append(cap.latest())
    assert reads[0]["expert.layer.2"].shape == (2, 32)  # one row per candidate (the prefix: one)
    for site in sites:
        torch.testing.assert_close(reads[0][site], reads[1][site], rtol=1e-5, atol=1e-6)


def test_capture_is_a_clone(policy):
    with policy.read(["expert.layer.6"]) as cap:
        policy.predict_action_chunk(observation())
    saved = cap.latest()["expert.layer.6"].clone()
    policy.predict_action_chunk(observation())  # a later chunk must not alter the earlier record
    torch.testing.assert_close(cap.records[0]["expert.layer.6"], saved)


def test_action_queue_and_determinism(policy):
    obs = observation()
    policy.reset(7)
    first = [policy.select_action(obs) for _ in range(6)]
    policy.reset(7)
    second = [policy.select_action(obs) for _ in range(6)]
    np.testing.assert_array_equal(np.array(first), np.array(second))
    chunk_flags = []
    policy.reset(7)
    for _ in range(6):
        policy.select_action(obs)
        chunk_flags.append(policy.new_chunk)
    n = policy.n_action_steps
    assert chunk_flags == [i % n == 0 for i in range(6)]


def test_chunk_noise_is_keyed_on_seed_and_step_so_flushing_keeps_runs_paired(policy):
    obs = observation()
    policy.reset(7)
    plain = [policy.select_action(obs) for _ in range(6)]  # chunks at steps 0 and 4
    policy.reset(7)
    flushed = []
    for t in range(6):
        if t in (2, 4):
            policy.flush()  # a new chunk at steps 2 and 4, no reseeding
        flushed.append(policy.select_action(obs))
        assert policy.new_chunk == (t in (0, 2, 4))
    np.testing.assert_array_equal(np.array(flushed[:2]), np.array(plain[:2]))
    assert np.abs(flushed[2] - plain[2]).max() > 1e-6  # step 2's chunk starts from step 2's noise
    np.testing.assert_array_equal(flushed[4], plain[4])  # same seed and step: the same chunk
    policy.reset(8)
    assert np.abs(policy.select_action(obs) - plain[0]).max() > 1e-6  # another episode seed


def test_candidate_chunks_share_one_prefix_and_candidate_zero_is_the_acted_chunk(policy):
    obs = observation()
    fired = []
    handle = policy.model.connector.register_forward_hook(lambda *a: fired.append(1))
    try:
        policy.reset(5)
        chunks = policy.predict_action_chunk(obs, num_samples=4)
    finally:
        handle.remove()
    assert chunks.shape == (4, *policy.chunk_shape) and len(fired) == 1
    assert min(np.abs(chunks[0] - chunks[i]).max() for i in (1, 2, 3)) > 1e-6
    policy.reset(5)
    np.testing.assert_array_equal(policy.predict_action_chunk(obs)[0], chunks[0])
    np.testing.assert_array_equal(policy.select_action(obs), chunks[0][0])
    noise = torch.zeros(2, *policy.chunk_shape)
    explicit = policy.predict_action_chunk(obs, num_samples=2, noise=noise)
    np.testing.assert_array_equal(explicit[0], explicit[1])
    with pytest.raises(ValueError, match="noise must be"):
        policy.predict_action_chunk(obs, num_samples=3, noise=noise)
    policy.reset(5)
    policy.enqueue(chunks[2])
    np.testing.assert_array_equal(policy.select_action(obs), chunks[2][0])
    assert policy.queued == policy.n_action_steps - 1 and policy.step == 1


def test_load_policy_factory_names_its_kinds(tiny_policy_dir):
    from vlashield.policies.factory import load_policy

    a, b = load_policy(tiny_policy_dir), load_policy(f"tinyvla:{tiny_policy_dir}")
    assert a.fingerprint() == b.fingerprint()
    with pytest.raises(ValueError, match="unknown policy kind 'robot'"):
        load_policy("robot:somewhere")


def test_bad_observations_rejected(policy):
    obs = observation()
    del obs["images"]["gripperPOV"]
    with pytest.raises(ValueError, match="gripperPOV"):
        policy.predict_action_chunk(obs)
    obs = observation()
    obs["state"] = np.array([np.nan, 0, 0, 0], np.float32)
    with pytest.raises(ValueError, match="finite"):
        policy.predict_action_chunk(obs)


def test_save_load_roundtrip_and_corrupt_file(policy, tmp_path):
    policy.save_pretrained(tmp_path / "p")
    loaded = TinyVLAPolicy.from_pretrained(tmp_path / "p")
    assert loaded.fingerprint() == policy.fingerprint()
    policy.reset(2)
    loaded.reset(2)
    np.testing.assert_array_equal(
        loaded.predict_action_chunk(observation())[0], policy.predict_action_chunk(observation())[0]
    )
    data = (tmp_path / "p" / "model.safetensors").read_bytes()
    (tmp_path / "p" / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        TinyVLAPolicy.from_pretrained(tmp_path / "p")


class SmolVLALikeExpert(nn.Module):
    """A toy with SmolVLA's quirk: the parent calls each layer's submodules, never the layer's forward."""

    def __init__(self, width=8, n_layers=3):
        super().__init__()
        self.layers = nn.ModuleList()
        for _ in range(n_layers):
            layer = nn.Module()
            layer.input_layernorm = nn.LayerNorm(width)
            layer.mlp = nn.Linear(width, width)
            self.layers.append(layer)
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, 2)

    def forward(self, h):
        h = h.clone()
        for layer in self.layers:
            h += layer.mlp(layer.input_layernorm(h))  # in place, so a capture that did not clone would drift
        return self.head(self.norm(h))


def test_generic_adapter_with_split_read_and_write_points():
    torch.manual_seed(0)
    model = SmolVLALikeExpert()
    sites = {
        "expert.layer.0": SiteSpec(
            "expert.layer.0",
            read=HookPoint("layers.1.input_layernorm", "input"),
            write=HookPoint("layers.0.mlp", "output"),
            width=8,
            per_denoise_step=True,
        ),
        "expert.layer.2": SiteSpec(
            "expert.layer.2",
            read=HookPoint("norm", "input"),
            write=HookPoint("layers.2.mlp", "output"),
            width=8,
            per_denoise_step=True,
        ),
    }
    x = torch.randn(1, 8)  # (B, D): no token axis, so reads keep the tensor itself (cloned)

    def predict(batch, noise):
        return model(batch["x"])[:, None].expand(len(noise), 4, 2)

    policy = HookedPolicy(
        model, sites, predict, chunk_shape=(4, 2), n_action_steps=2, preprocess=lambda obs: {"x": obs}
    )
    with policy.read(["expert.layer.0"]) as cap:
        base = policy.predict_action_chunk(x)[0]
    h0 = x + model.layers[0].mlp(model.layers[0].input_layernorm(x))
    torch.testing.assert_close(cap.latest()["expert.layer.0"], h0)
    delta = torch.randn(8)
    with policy.write("expert.layer.0", delta), policy.read(["expert.layer.0"]) as cap2:
        policy.predict_action_chunk(x)
    torch.testing.assert_close(cap2.latest()["expert.layer.0"], h0 + delta)
    np.testing.assert_array_equal(policy.predict_action_chunk(x)[0], base)
    # the toy edits its residual stream in place after the read: a site marked stable is refused by name
    policy.hooks.sites = {n: dataclasses.replace(spec, stable=True) for n, spec in sites.items()}
    with pytest.raises(RuntimeError, match=r"'expert\.layer\.0' is marked stable but the model edited"):
        with policy.read(["expert.layer.0"]):
            policy.predict_action_chunk(x)
    with pytest.raises(ValueError, match="does not exist"):
        HookedPolicy(
            model,
            {"bad": SiteSpec("bad", HookPoint("layers.9"), None, 8, True)},
            predict,
            chunk_shape=(4, 2),
            n_action_steps=1,
        )


def test_chunk_jacobian_matches_finite_differences_and_leaves_acting_unchanged(policy):
    obs = observation(4)
    policy.reset(5)
    with policy.read(["expert.layer.3"]) as capture:
        jacobian = policy.chunk_jacobian(obs, "expert.layer.3")
        chunk = policy.predict_action_chunk(obs)[0]
        assert len(capture.records) == 1  # the Jacobian's passes left no reads behind
    policy.reset(5)
    np.testing.assert_array_equal(chunk, policy.predict_action_chunk(obs)[0])  # same noise as without it
    assert jacobian.shape == (chunk.size, 32)
    direction = torch.randn(32, generator=torch.Generator().manual_seed(1)).double()
    eps = 1e-3
    moved = []
    for sign in (1, -1):
        policy.reset(5)
        with policy.write("expert.layer.3", (sign * eps * direction).float()):
            moved.append(policy.predict_action_chunk(obs)[0].ravel())
    finite = (moved[0] - moved[1]) / (2 * eps)
    np.testing.assert_allclose(jacobian @ direction.numpy(), finite, atol=2e-3, rtol=0.05)
    assert policy.queued == 0
    policy.reset(5)
    policy.select_action(obs)
    assert policy.queued == policy.n_action_steps - 1


def test_policy_and_perturbed_env_state_restore_reproduces_the_episode(tiny_policy_dir):
    """A branch restored at step t and run without injection is the original episode, step for step."""
    from vlashield.envs.perturbations import PerturbedEnv, make_variant
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.episode import observed_env

    policy = load_policy(tiny_policy_dir)
    for variant in ("camera_shift/continuous", "action_noise/continuous"):
        env = PerturbedEnv(observed_env("push", policy), make_variant(variant, task="push"))
        obs, _ = env.reset(11)
        policy.reset(11)
        actions, states, snap = [], [], None
        for t in range(30):
            if t == 13:  # mid-chunk: the queue holds actions
                snap, policy_state = env.snapshot(), policy.get_state()
                assert policy.queued > 0
            action = policy.select_action(obs)
            obs, *_ = env.step(action)
            actions.append(action)
            states.append(obs["state"].copy())
        images = np.asarray(obs["images"]["corner"])
        obs = env.restore(snap)
        policy.set_state(policy_state)
        for t in range(13, 30):
            action = policy.select_action(obs)
            obs, *_ = env.step(action)
            np.testing.assert_array_equal(action, actions[t])
            np.testing.assert_array_equal(obs["state"], states[t])
        np.testing.assert_array_equal(np.asarray(obs["images"]["corner"]), images)
