"""TinyVLA behind the site protocol, saved and loaded as safetensors + JSON config."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file

from vlashield.config import config_from_dict, config_to_dict, save_tensors
from vlashield.envs.actions import named_action_space
from vlashield.io import write_json
from vlashield.policies.base import ChunkDecoder, ObservationSpec
from vlashield.policies.hooked import HookedPolicy
from vlashield.policies.sites import HookPoint, SiteSpec
from vlashield.policies.tinyvla.configuration_tinyvla import TinyVLAConfig
from vlashield.policies.tinyvla.modeling_tinyvla import TinyVLA
from vlashield.policies.tinyvla.processor_tinyvla import TinyVLAProcessor

__all__ = ["PRETRAINED_DIR", "TinyVLAPolicy", "tinyvla_sites"]

PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def tinyvla_sites(cfg: TinyVLAConfig) -> dict[str, SiteSpec]:
    """Every residual stream of TinyVLA as a site (TinyVLA's blocks have their own forward and never edit
    a tensor in place: every site is read by reference, ``stable``)."""

    def site(name, module, width, per_step, text):
        point = HookPoint(module, "output")
        return name, SiteSpec(name, point, point, width, per_step, text, stable=True)

    entries = [
        site(
            f"vision.layer.{i}",
            f"vision.layers.{i}",
            cfg.vision_channels[-1],
            False,
            f"visual tokens after vision layer {i}",
        )
        for i in range(cfg.vision_layers)
    ]
    entries.append(site("vision.out", "connector", cfg.width, False, "visual tokens handed to the VLM"))
    entries += [
        site(
            f"text.layer.{i}", f"vlm.layers.{i}", cfg.width, False, f"[visual; language] after VLM layer {i}"
        )
        for i in range(cfg.vlm_layers)
    ]
    entries += [
        site(
            f"expert.layer.{k}",
            f"expert.layers.{k}",
            cfg.expert_width,
            True,
            f"[state; action] tokens after expert layer {k} ({'self' if k % 2 == 0 else 'cross'}-attention)",
        )
        for k in range(cfg.expert_layers)
    ]
    return dict(entries)


class TinyVLAPolicy(HookedPolicy):
    """The frozen TinyVLA: ``select_action(obs)`` with an action queue, and named sites."""

    def __init__(self, model: TinyVLA):
        cfg = model.config
        self.config = cfg
        self.processor = TinyVLAProcessor(cfg)
        super().__init__(
            model,
            tinyvla_sites(cfg),
            model.sample_actions,
            chunk_shape=(cfg.chunk_size, cfg.action_dim),
            n_action_steps=cfg.n_action_steps,
            preprocess=self.processor,
            name="tinyvla",
            action_space=named_action_space(cfg.action_space, cfg.action_dim),
            decoder=ChunkDecoder(
                encode=lambda batch: {
                    "context": model.embed_prefix(batch["images"], batch["tokens"]),
                    "state": batch["state"],
                },
                decode=lambda enc, noise: model.decode(enc["context"], enc["state"], noise),
            ),
        )

    @property
    def observation(self) -> ObservationSpec:
        return ObservationSpec(tuple(self.config.cameras), self.config.image_size)

    @property
    def capture_sites(self) -> list[str]:
        """The default six expert layers read by the shield."""
        return [f"expert.layer.{k}" for k in self.config.capture_layers]

    def save_pretrained(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        save_tensors(path / "model.safetensors", self.model.state_dict())
        write_json(path / "config.json", config_to_dict(self.config))

    @classmethod
    def from_pretrained(cls, path: str | Path = PRETRAINED_DIR) -> TinyVLAPolicy:
        path = Path(path)
        for name in ("config.json", "model.safetensors"):
            if not (path / name).exists():
                raise FileNotFoundError(f"{path / name} not found: not a TinyVLA checkpoint folder")
        cfg = config_from_dict(TinyVLAConfig, json.loads((path / "config.json").read_text()))
        model = TinyVLA(cfg)
        try:
            weights = load_file(str(path / "model.safetensors"))
        except Exception as err:  # safetensors raises its own error types for truncated/corrupt files
            raise ValueError(f"{path / 'model.safetensors'} is corrupt or truncated ({err})") from err
        missing, unexpected = model.load_state_dict(weights, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{path} does not match its config: missing weights {sorted(missing)[:5]}, "
                f"unexpected weights {sorted(unexpected)[:5]}"
            )
        model.requires_grad_(False)
        return cls(model)
