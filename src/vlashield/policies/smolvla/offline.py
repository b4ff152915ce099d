"""SmolVLA built offline with random weights: for tests, timings and trying the pipeline without a GPU.

Same classes as SmolVLA-base (LeRobot's ``SmolVLAPolicy`` over a SmolVLM with a Llama text model and a
SigLIP vision model, its processors, a byte-level BPE tokenizer with SmolVLM's special tokens), at the
sizes of an :class:`OfflineSmolVLAConfig`: ``TINY`` (~0.4 M parameters, the embedded Meta-World
benchmark's cameras, state and action), ``SMALL`` (for behaviour cloning on a CPU) or ``BASE``
(SmolVLA-base's dimensions, ~450 M, LIBERO's 8-d state and 7-d action). The VLM's config, tokenizer and
processor are written under ``DIR/vlm/`` and the policy names that folder by absolute path (build it
where it is used).

``offline_smolvla(cfg, DIR)`` returns an adapter in memory; ``build_tiny_smolvla(DIR)`` also saves the
checkpoint (``config.json``, ``model.safetensors``, the two processor files) for
``load_policy("smolvla:DIR")``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from vlashield.envs.actions import named_action_space
from vlashield.policies.smolvla.imports import require_lerobot

__all__ = ["BASE", "SIZES", "SMALL", "TINY", "OfflineSmolVLAConfig", "build_tiny_smolvla", "offline_smolvla"]

SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}


@dataclass(frozen=True)
class OfflineSmolVLAConfig:
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    image_size: int = 64  # the cameras' square images, pixels
    vlm_image_size: int = 64  # SigLIP's input (SmolVLA resizes with padding to it); patches of 16
    state_dim: int = 4
    action_dim: int = 4
    action_space: str = "metaworld"  # the space the actions are in (vlashield.envs.actions)
    text_width: int = 64
    text_layers: int = 4  # the expert has as many, 0.75 as wide
    text_heads: int = 4
    text_kv_heads: int = 2
    text_intermediate: int = 128
    vision_width: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    vision_intermediate: int = 64
    scale_factor: int = 2  # the connector's pixel shuffle
    vocab_size: int = 300  # embedding rows (the trained BPE tokenizer uses at most this many)
    chunk_size: int = 8
    n_action_steps: int = 4
    num_steps: int = 3  # Euler steps per chunk
    seed: int = 0


TINY = OfflineSmolVLAConfig()
# SmolVLA-base: SmolVLM2-500M cut to 16 text layers (960 wide), a 720-wide expert, SigLIP-base at 512 px
BASE = OfflineSmolVLAConfig(
    image_size=256,
    vlm_image_size=512,
    state_dim=8,
    action_dim=7,
    action_space="libero",
    text_width=960,
    text_layers=16,
    text_heads=15,
    text_kv_heads=5,
    text_intermediate=2560,
    vision_width=768,
    vision_layers=12,
    vision_heads=12,
    vision_intermediate=3072,
    scale_factor=4,
    vocab_size=49280,
    chunk_size=50,
    n_action_steps=50,
    num_steps=10,
)
# between the two, for behaviour cloning on two CPU cores (LIBERO): ~3 M parameters, 16 visual tokens a
# camera (64 px renders padded to 128, patches of 16, pixel shuffle 2), 16-action chunks, 8 executed
SMALL = OfflineSmolVLAConfig(
    vlm_image_size=128,
    text_width=128,
    text_layers=4,
    text_intermediate=256,
    vision_width=64,
    vision_layers=4,
    vision_heads=4,
    vision_intermediate=128,
    chunk_size=16,
    n_action_steps=8,
    num_steps=5,
)
SIZES = {"tiny": TINY, "small": SMALL, "base": BASE}  # ``vla-shield policy train --kind smolvla --size``


def _tokenizer(cfg: OfflineSmolVLAConfig, instructions: tuple[str, ...] = ()):
    """A byte-level BPE trained on the embedded benchmark's instructions and ``instructions`` (any text
    tokenizes; these words become whole tokens)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from vlashield.envs.tasks import TASKS

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=min(cfg.vocab_size, 1000),
        special_tokens=["<|endoftext|>", *SPECIAL_TOKENS.values()],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    corpus = [text for task in TASKS.values() for text in task.instructions] + list(instructions)
    bpe.train_from_iterator(corpus, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        bos_token="<|endoftext|>",
        eos_token="<end_of_utterance>",
        pad_token="<|endoftext|>",
        extra_special_tokens=SPECIAL_TOKENS,
    )


def _write_vlm(cfg: OfflineSmolVLAConfig, folder: Path, instructions: tuple[str, ...] = ()) -> None:
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    folder.mkdir(parents=True, exist_ok=True)
    tokenizer = _tokenizer(cfg, instructions)
    SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "vocab_size": max(cfg.vocab_size, len(tokenizer)),
            "hidden_size": cfg.text_width,
            "intermediate_size": cfg.text_intermediate,
            "num_hidden_layers": cfg.text_layers,
            "num_attention_heads": cfg.text_heads,
            "num_key_value_heads": cfg.text_kv_heads,
            "head_dim": cfg.text_width // cfg.text_heads,
            "max_position_embeddings": 8192,
        },
        vision_config={
            "hidden_size": cfg.vision_width,
            "intermediate_size": cfg.vision_intermediate,
            "num_hidden_layers": cfg.vision_layers,
            "num_attention_heads": cfg.vision_heads,
            "image_size": cfg.vlm_image_size,
            "patch_size": 16,
        },
        scale_factor=cfg.scale_factor,
        image_token_id=tokenizer.convert_tokens_to_ids(SPECIAL_TOKENS["image_token"]),
    ).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=(cfg.vlm_image_size // 16 // cfg.scale_factor) ** 2,
    ).save_pretrained(folder)


def _lerobot_parts(
    cfg: OfflineSmolVLAConfig,
    folder: Path,
    device: str = "cpu",
    instructions: tuple[str, ...] = (),
    stats: dict[str, dict[str, Any]] | None = None,
) -> tuple[Any, Any, Any]:
    """(SmolVLAPolicy, preprocessor, postprocessor), random weights seeded by ``cfg.seed``, on ``device``;
    ``stats`` (LeRobot's dataset statistics, e.g. ``{"observation.state": {"mean": ..., "std": ...}}``)
    set the processors' normalisation (None: none)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    _write_vlm(cfg, folder / "vlm", instructions)
    image = PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size))
    config = SmolVLAConfig(
        vlm_model_name=str(folder / "vlm"),
        load_vlm_weights=False,
        chunk_size=cfg.chunk_size,
        n_action_steps=cfg.n_action_steps,
        num_steps=cfg.num_steps,
        resize_imgs_with_padding=(cfg.vlm_image_size, cfg.vlm_image_size),
        num_vlm_layers=cfg.text_layers,
        input_features={
            **{f"observation.images.{c}": image for c in cfg.cameras},
            "observation.state": PolicyFeature(FeatureType.STATE, (cfg.state_dim,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))},
        device=device,
    )
    torch.manual_seed(cfg.seed)
    policy = SmolVLAPolicy(config).to(device).eval()
    policy.requires_grad_(False)
    return (policy, *make_smolvla_pre_post_processors(config, dataset_stats=stats))


def offline_smolvla(
    cfg: OfflineSmolVLAConfig,
    folder: str | Path,
    device: str = "cpu",
    instructions: tuple[str, ...] = (),
    stats: dict[str, dict[str, Any]] | None = None,
) -> Any:
    """A random-weight SmolVLA adapter of ``cfg``'s sizes on ``device`` (its VLM files under
    ``folder/vlm``, its tokenizer trained on ``instructions`` too, ``stats`` as in :func:`_lerobot_parts`)."""
    require_lerobot()
    from vlashield.policies.smolvla.policy_smolvla import SmolVLAAdapter

    parts = _lerobot_parts(cfg, Path(folder).resolve(), device, instructions, stats)
    return SmolVLAAdapter(*parts, action_space=named_action_space(cfg.action_space, cfg.action_dim))


def build_tiny_smolvla(path: str | Path, cfg: OfflineSmolVLAConfig = TINY) -> Path:
    """Write a random-weight SmolVLA checkpoint folder at ``path`` (module doc); returns the path."""
    path = Path(path).resolve()
    offline_smolvla(cfg, path).save_pretrained(path)
    return path
