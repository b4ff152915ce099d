"""Paired videos: base (left) and shield (right) from the same seed, side by side, with the shield's p_t
under the frames. Only the pairs to be filmed are re-run (from their seeds, so they replay exactly); the
evaluation itself keeps no frames. MP4 (H.264) through imageio's ffmpeg writer."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

if TYPE_CHECKING:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

__all__ = ["film_pairs", "side_by_side"]

SCALE = 3  # policy camera images (96 px) are upscaled this much
STRIP = 96  # pixels of the risk strip under the frames
FPS = 20


def _strip(risk: list[float | None], acted: str, length: int, width: int, gate: dict[str, Any]) -> np.ndarray:
    """(STRIP, width, 3) uint8: p_t over the episode, thresholds and acted steps (no cursor)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(width / 100, STRIP / 100), dpi=100)
    ax = fig.add_axes((0.0, 0.05, 1.0, 0.9))
    t = np.arange(len(risk))
    p = np.array([np.nan if v is None else v for v in risk], dtype=float)
    ax.plot(t, p, color="C0", lw=1.2)
    on = np.array([c == "1" for c in acted], dtype=bool)
    if on.any():
        ax.fill_between(t, 0, 1, where=on[: len(t)], color="C1", alpha=0.3, step="mid", lw=0)
    ax.axhline(gate["delta_high"], color="C3", lw=0.8)
    ax.axhline(gate["delta_low"], color="C3", lw=0.8, ls=":")
    ax.set_xlim(0, max(length - 1, 1))
    ax.set_ylim(0, 1)
    ax.axis("off")
    fig.canvas.draw()
    image = np.asarray(cast("FigureCanvasAgg", fig.canvas).buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def side_by_side(base: list[np.ndarray], shield: list[np.ndarray], strip: np.ndarray) -> list[np.ndarray]:
    """Frames (H*SCALE + STRIP, 2*W*SCALE, 3): the two runs padded with their last frame to the longer
    one, and a cursor on the strip at each step."""
    length = max(len(base), len(shield))
    frames = []
    for t in range(length):
        left = base[min(t, len(base) - 1)]
        right = shield[min(t, len(shield) - 1)]
        top = np.concatenate([left, right], axis=1).repeat(SCALE, axis=0).repeat(SCALE, axis=1)
        under = strip.copy()
        x = round(t / max(length - 1, 1) * (under.shape[1] - 1))
        under[:, max(x - 1, 0) : x + 1] = 0
        frames.append(np.concatenate([top, under], axis=0))
    return frames


def _halted(actor: Any) -> bool:
    """A shield's safe stop (the bare policy never halts)."""
    return bool(getattr(actor, "halted", False))


def film_pairs(
    run: str | Path, n: int, progress: Callable[[int, int], None] | None = None
) -> list[dict[str, Any]]:
    """Film up to ``n`` selected pairs of the chosen arm (report.figures.select_pairs) into
    ``RUN/videos/*.mp4``; returns their descriptions (summary.json's ``videos``)."""
    import json

    import imageio.v2 as imageio
    import torch

    from vlashield.io import read_jsonl
    from vlashield.layout import ARMS
    from vlashield.policies.factory import load_policy
    from vlashield.report.figures import select_pairs
    from vlashield.rollout.episode import EpisodeEnvs, run_episode
    from vlashield.shield.artifact import load_shield

    torch.set_num_threads(1)
    run = Path(run)
    spec = json.loads((run / "closed_loop" / "chosen" / "closed_loop.config.json").read_text())
    policy = load_policy(spec["config"]["policy"])
    shield = load_shield(run / ARMS["chosen"], policy)
    gate = json.loads((run / ARMS["chosen"] / "shield.json").read_text())["config"]["gate"]
    envs = EpisodeEnvs(policy)
    selected = select_pairs(read_jsonl(run / "closed_loop" / "chosen" / "pairs.jsonl"), n)
    out_dir = run / "videos"
    out_dir.mkdir(parents=True, exist_ok=True)
    made = []
    for i, (why, pair) in enumerate(selected):
        task, family, seed = pair["task"], pair["family"], pair["seed"]
        frames = {}
        for arm, actor in (("base", policy), ("shield", shield)):
            traj = run_episode(
                envs(task, family),
                actor,
                seed,
                keep_images=True,
                stop=functools.partial(_halted, actor),
            )
            camera = next(iter(traj.images))
            frames[arm] = list(traj.images[camera])
            if arm == "shield" and traj.success != pair["shield_success"]:
                raise RuntimeError(f"{task} {family} seed {seed}: the re-run does not replay the stored pair")
        width = 2 * frames["base"][0].shape[1] * SCALE
        strip = _strip(pair["risk"], pair["acted"], max(map(len, frames.values())), width, gate)
        name = f"{i:02d}_{why}_{task}_{family}_{seed}.mp4".replace("/", "-")
        path = out_dir / name
        writer: Any  # imageio's ffmpeg writer
        with imageio.get_writer(path, fps=FPS, codec="libx264", quality=7, macro_block_size=16) as writer:
            for frame in side_by_side(frames["base"], frames["shield"], strip):
                writer.append_data(frame)
        made.append(
            {
                "file": f"videos/{name}",
                "task": task,
                "family": family,
                "seed": seed,
                "base_success": bool(pair["base"]["success"]),
                "shield_success": bool(pair["shield_success"]),
                "why": why,
            }
        )
        if progress is not None:
            progress(i + 1, len(selected))
    return made
