"""LeRobot's SmolVLA behind the site protocol: its pre/post processors, named sites, N candidate chunks
from one prefix pass.

Sites (``smolvla_sites``; module paths as in lerobot 0.4.4-0.6). SmolVLA calls a decoder layer's
submodules, never the layer's own ``forward``, so a residual stream is read where the next module takes
it in and written where the layer's MLP hands it back (the layer adds its residual to that output):

- ``expert.layer.k``: read at the input of expert layer k+1's ``input_layernorm`` (the expert's final
  ``norm`` after the last layer), written at the output of expert layer k's ``mlp``;
- ``text.layer.i``: the same on the VLM's text layers (the text model's ``norm`` after the last);
- ``vision.layer.i``: read and written at the output of SigLIP encoder layer i;
- ``vision.out``: read and written at the output of the connector (the visual tokens handed to the VLM).

When they fire, per chunk: expert sites once per Euler step (``num_steps``, 10 for SmolVLA-base) over the
chunk's ``chunk_size`` action tokens only (the prefix pass fills the KV cache without the expert); a read
keeps the mean over steps (``step="mean"``) or one step, and a write touches every step or the listed ones.
Text sites fire once, in the prefix pass, over [image tokens; language tokens (padding included); state
token]. Vision sites fire once per camera (a read's mean is over cameras too, a write edits every camera).
Candidate chunks share the prefix: text and vision sites fire once for all N, expert sites over the N.

Per-step risk and ``n_action_steps``: activations change only when a chunk is computed, every
``n_action_steps`` control steps (50 for SmolVLA-base, which also re-plans rarely); the shield's monitor
repeats the last chunk's record in between, so risk reacts to a chunk, and a correction acts on the next
chunk (the shield flushes the queue when it engages). Executing fewer actions per chunk (the checkpoint's
``n_action_steps``) makes risk finer at the cost of a chunk per step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlashield.envs.actions import ActionSpec, named_action_space
from vlashield.io import read_json, write_json
from vlashield.policies.base import ObservationSpec
from vlashield.policies.hooked import HookedPolicy
from vlashield.policies.sites import HookPoint, SiteSpec
from vlashield.policies.smolvla.imports import require_lerobot

__all__ = ["LEROBOT_CAMERA_NAMES", "SmolVLAAdapter", "feature_of_camera", "smolvla_sites"]

IMAGE_PREFIX = "observation.images."
# the SmolVLA shipped with vla-shield (``load_policy("smolvla-libero")``; how it was trained: docs/lerobot.md)
PRETRAINED_LIBERO = Path(__file__).parent / "pretrained_libero"
DECLARED = "vlashield.json"  # beside LeRobot's files: what its config has no field for (the action space)
# LeRobot's LIBERO features name the cameras ``image`` (agentview) and ``image2`` (the wrist camera)
LEROBOT_CAMERA_NAMES = {"image": "agentview", "image2": "robot0_eye_in_hand"}
EXPERT = "model.vlm_with_expert.lm_expert"


def feature_of_camera(camera: str) -> str:
    """The image feature name (after ``observation.images.``) that a checkpoint gives ``camera``: LeRobot's
    LIBERO names for LIBERO's cameras, the camera's own name otherwise (the inverse of the adapter's
    default mapping)."""
    return {v: k for k, v in LEROBOT_CAMERA_NAMES.items()}.get(camera, camera)


VLM = "model.vlm_with_expert.vlm.model"


def _stream_sites(prefix: str, stem: str, layers: int, width: int, per_step: bool, what: str):
    """Residual-stream sites of a decoder stack: read entering layer k+1 (its final norm after the last),
    written at layer k's MLP output."""
    entries = {}
    for k in range(layers):
        after = f"{stem}.layers.{k + 1}.input_layernorm" if k + 1 < layers else f"{stem}.norm"
        entries[f"{prefix}.layer.{k}"] = SiteSpec(
            f"{prefix}.layer.{k}",
            read=HookPoint(after, "input"),
            write=HookPoint(f"{stem}.layers.{k}.mlp", "output"),
            width=width,
            per_denoise_step=per_step,
            description=f"{what} after layer {k}",
        )
    return entries


def smolvla_sites(policy: Any) -> dict[str, SiteSpec]:
    """Every site of a LeRobot ``SmolVLAPolicy`` (module doc)."""
    wrapper = policy.model.vlm_with_expert
    text_cfg = wrapper.config.text_config
    vision_cfg = wrapper.config.vision_config
    sites = {}
    for i in range(len(wrapper.get_vlm_model().vision_model.encoder.layers)):
        point = HookPoint(f"{VLM}.vision_model.encoder.layers.{i}", "output")
        sites[f"vision.layer.{i}"] = SiteSpec(
            f"vision.layer.{i}",
            point,
            point,
            vision_cfg.hidden_size,
            False,
            f"SigLIP patch tokens after layer {i}",
        )
    point = HookPoint(f"{VLM}.connector", "output")
    sites["vision.out"] = SiteSpec(
        "vision.out", point, point, text_cfg.hidden_size, False, "visual tokens handed to the VLM"
    )
    sites |= _stream_sites(
        "text",
        f"{VLM}.text_model",
        wrapper.num_vlm_layers,
        text_cfg.hidden_size,
        False,
        "[image; language; state] prefix tokens",
    )
    sites |= _stream_sites(
        "expert", EXPERT, wrapper.num_expert_layers, wrapper.expert_hidden_size, True, "action tokens"
    )
    return sites


class SmolVLAAdapter(HookedPolicy):
    model: Any  # LeRobot's SmolVLAPolicy (its attributes are lerobot's, untyped here)

    """A frozen LeRobot ``SmolVLAPolicy`` with its processors: ``select_action(obs)`` on vla-shield's
    observation dicts (``images`` camera -> (H, W, 3) uint8, ``state``, ``instruction``) and named sites.

    ``cameras`` maps each of the checkpoint's image features (``observation.images.<name>``) to the
    environment camera that feeds it; by default the camera called ``<name>``, except LeRobot's LIBERO
    names ``image`` / ``image2`` (agentview / robot0_eye_in_hand).
    """

    def __init__(
        self,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        cameras: dict[str, str] | None = None,
        action_space: ActionSpec | None = None,
    ):
        require_lerobot()
        cfg = policy.config
        if not cfg.use_cache:
            raise ValueError(
                "this SmolVLA config has use_cache=False; candidate chunks share the prefix's KV "
                "cache, so the shield needs use_cache=True (the default)"
            )
        self.lerobot_config = cfg
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        features = {key: tuple(f.shape) for key, f in cfg.image_features.items()}
        if not features:
            raise ValueError("this SmolVLA checkpoint has no image features")
        cameras = dict(cameras or {})
        unknown = [key for key in cameras if key not in features]
        if unknown:
            raise ValueError(
                f"cameras names unknown image features {unknown}; the checkpoint has {list(features)}"
            )
        self.camera_of = {}
        for key in features:
            name = key.removeprefix(IMAGE_PREFIX)
            self.camera_of[key] = cameras.get(key, LEROBOT_CAMERA_NAMES.get(name, name))
        sizes = {shape[1:] for shape in features.values()}
        if len(sizes) != 1 or len({*next(iter(sizes))}) != 1:
            raise ValueError(
                f"vla-shield renders square images of one size; this checkpoint wants {features}"
            )
        self.image_size = next(iter(sizes))[0]
        self.state_dim = cfg.robot_state_feature.shape[0]
        self.action_dim = cfg.action_feature.shape[0]
        super().__init__(
            policy,
            smolvla_sites(policy),
            self._sample,
            chunk_shape=(cfg.chunk_size, self.action_dim),
            noise_shape=(cfg.chunk_size, cfg.max_action_dim),
            n_action_steps=cfg.n_action_steps,
            preprocess=self._batch,
            name="smolvla",
            action_space=action_space,
        )

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        device: str | None = None,
        cameras: dict[str, str] | None = None,
        action_space: str | None = None,
    ) -> SmolVLAAdapter:
        """A SmolVLA checkpoint (a local folder or, on a machine with hub access, a hub id) with the
        processors saved beside it; ``device`` defaults to CUDA when available. ``action_space``: the
        space its actions are in (vlashield.envs.actions); by default the one the folder's
        ``vlashield.json`` declares (written by :meth:`save_pretrained`), else a generic one."""
        require_lerobot()
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import make_pre_post_processors
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        local = Path(path)
        if local.exists():
            missing = [
                name
                for name in (
                    "config.json",
                    "model.safetensors",
                    "policy_preprocessor.json",
                    "policy_postprocessor.json",
                )
                if not (local / name).exists()
            ]
            if missing:
                raise FileNotFoundError(
                    f"{local} is not a SmolVLA checkpoint with processors: missing {missing}"
                )
        elif str(path).startswith((".", "/", "~")) or str(path).count("/") != 1:
            raise FileNotFoundError(
                f"{path} does not exist (give a checkpoint folder or a hub id owner/name)"
            )
        config = PreTrainedConfig.from_pretrained(str(path))
        if config.type != "smolvla":
            raise ValueError(f"{path} holds a {config.type!r} policy, not SmolVLA")
        overrides: dict[str, dict[str, Any]] = {}
        # an offline-built checkpoint carries its VLM files: follow them when moved, or named relatively
        own_vlm, named = local / "vlm", Path(config.vlm_model_name)
        if own_vlm.is_dir() and (not named.is_absolute() or not named.exists()):
            config.vlm_model_name = str(own_vlm.resolve())
            overrides["tokenizer_processor"] = {"tokenizer_name": config.vlm_model_name}
        config.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        policy = SmolVLAPolicy.from_pretrained(str(path), config=config)
        overrides["device_processor"] = {"device": config.device}
        pre, post = make_pre_post_processors(
            config, pretrained_path=str(path), preprocessor_overrides=overrides
        )
        policy.requires_grad_(False)
        declared = local / DECLARED
        if action_space is None and declared.exists():
            action_space = read_json(declared)["action_space"]
        space = named_action_space(action_space or "generic", policy.config.action_feature.shape[0])
        return cls(policy.eval(), pre, post, cameras, space)

    def save_pretrained(self, path: str | Path) -> None:
        """The checkpoint folder ``from_pretrained`` reads: LeRobot's policy files, both processors, and
        what LeRobot's config has no field for (``vlashield.json``: the action space)."""
        self.model.save_pretrained(Path(path))
        for processor in (self.preprocessor, self.postprocessor):
            processor.save_pretrained(Path(path))
        write_json(Path(path) / DECLARED, {"action_space": self.action_space.name})

    @property
    def observation(self) -> ObservationSpec:
        return ObservationSpec(tuple(self.camera_of.values()), self.image_size)

    @property
    def capture_sites(self) -> list[str]:
        """Six expert layers spread over the upper three quarters of the expert (all of a small one)."""
        layers = self.model.model.vlm_with_expert.num_expert_layers
        picks = np.unique(np.linspace(layers // 4, layers - 1, min(6, layers)).round().astype(int))
        return [f"expert.layer.{k}" for k in picks]

    def _batch(self, obs: dict[str, Any]) -> dict[str, Any]:
        """vla-shield's observation -> SmolVLA's preprocessed batch (images in [0, 1], state, task)."""
        images: dict[str, np.ndarray] = {}
        for key, camera in self.camera_of.items():
            if camera not in obs["images"]:
                raise KeyError(
                    f"SmolVLA reads camera {camera!r} (feature {key}); the observation has "
                    f"{list(obs['images'])}"
                )
            image = np.asarray(obs["images"][camera])
            if image.shape != (self.image_size, self.image_size, 3) or image.dtype != np.uint8:
                raise ValueError(
                    f"camera {camera!r}: expected ({self.image_size}, {self.image_size}, 3) uint8, "
                    f"got {image.shape} {image.dtype}"
                )
            images[key] = image
        state = np.asarray(obs["state"], dtype=np.float32)
        if state.shape != (self.state_dim,) or not np.isfinite(state).all():
            raise ValueError(f"SmolVLA expects a finite ({self.state_dim},) state, got {state.tolist()}")
        return self.preprocess_frames(images, state, obs["instruction"])

    def preprocess_frames(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray,
        task: str | list[str],
        actions: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """The preprocessor's batch from one frame or a batch of them: ``images`` image feature ->
        (..., H, W, 3) uint8, ``state`` (..., state_dim), ``task`` an instruction (or one per frame);
        ``actions`` (..., chunk_size, action_dim), for training, normalised as the postprocessor undoes."""
        frame: dict[str, Any] = {
            key: torch.from_numpy(np.array(image)).movedim(-1, -3).float() / 255.0
            for key, image in images.items()
        }
        frame["observation.state"] = torch.from_numpy(np.asarray(state, dtype=np.float32))
        frame["task"] = task
        if actions is not None:
            frame["action"] = torch.from_numpy(np.asarray(actions, dtype=np.float32))
        return self.preprocessor(frame)

    def _sample(self, batch: dict[str, Any], noise: torch.Tensor) -> torch.Tensor:
        """N chunks from one prefix pass: (N, chunk_size, max_action_dim) noise -> (N, chunk_size,
        action_dim) actions in the environment's units. The Euler loop is SmolVLA's ``sample_actions``
        (lerobot), with the prefix's KV cache shared by the N noise draws."""
        from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        policy, model = self.model, self.model.model
        images, image_masks = policy.prepare_images(batch)
        state = policy.prepare_state(batch)
        prefix, pad_masks, att_masks = model.embed_prefix(
            images, image_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state=state
        )
        _, cache = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[prefix, None],
            use_cache=True,
            fill_kv_cache=True,
        )
        n = len(noise)
        cache = {layer: {k: v.expand(n, *v.shape[1:]) for k, v in kv.items()} for layer, kv in cache.items()}
        pad_masks = pad_masks.expand(n, -1)
        x_t = noise.to(device=state.device, dtype=torch.float32)
        dt = -1.0 / model.config.num_steps
        for step in range(model.config.num_steps):
            time = torch.tensor(1.0 + step * dt, dtype=torch.float32, device=state.device).expand(n)
            x_t = x_t + dt * model.denoise_step(
                prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_t, timestep=time
            )
        actions = x_t[:, :, : self.action_dim]
        if self.lerobot_config.adapt_to_pi_aloha:
            actions = policy._pi_aloha_encode_actions(actions)
        return self.postprocessor(actions).cpu()
