"""Probe the view rectifier on first images: what it finds under every corruption, how much each correction
brings the image closer to the nominal view, and the fit-quality threshold chosen from that.

    python benchmarks/rectifier_probes.py [--episodes 6] [--seed 8600000]

For every variant of the corruption suite at every severity of ``STRENGTH_GRIDS["corruptions"]`` (and Table
1's blur and camera shift at their defaults, and nominal), the first image of ``--episodes`` probe episodes
per task is calibrated by ``fit_view``'s rectifier with the fit-quality test off (``min_gain`` =
``min_explained`` = 0: every correction that brings the image closer at all is kept, with its gain). Per
variant and severity: how often each correction (light, noise, blur by kind, turn) is kept and its gains.
Then the check of the shipped ``min_gain`` (0.2): it must exceed twice every gain any correction reached on
a nominal first image (so that nominal episodes are never rectified on probe seeds; ``safe_min_gains`` lists
the candidates that do; ``min_explained`` stays at its default 0.5); the shipped setting is re-run on every
image and its rectified share per variant is recorded (``chosen_rectified``). Also the time per calibration,
and the Wiener deconvolution written here against ``skimage.restoration.wiener`` on the same image and PSF.

Probe seeds ``seeds.SAMPLES["rectifier_probes"]`` (8,600,000+; none used by any tuning or evaluation).
``benchmarks/results/rectifier_probes.json``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from collections import defaultdict

import cv2
import numpy as np
import torch

from vlashield import seeds
from vlashield.envs.perturbations import STRENGTH_GRIDS
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.io import code_version, write_json
from vlashield.policies.factory import load_policy
from vlashield.rectification.deblur import Blur, wiener_deconvolve
from vlashield.rectification.view import ViewConfig, fit_view
from vlashield.rollout.episode import first_images

GAIN_CANDIDATES = (0.05, 0.1, 0.15, 0.2, 0.3, 0.4)


def summary(gains: list[float], images: int) -> dict[str, float]:
    """How often a correction was kept (share of images) and its gains."""
    return {"share": len(gains) / images, "gain_median": float(np.median(gains)),
            "gain_min": float(np.min(gains)), "gain_max": float(np.max(gains))}  # fmt: skip


def cells() -> list[tuple[str, float | None]]:
    out: list[tuple[str, float | None]] = [("nominal", None), ("image_blur/continuous", None)]
    out.append(("camera_shift/continuous", None))
    for variant, grid in STRENGTH_GRIDS["corruptions"].items():
        out += [(variant, s) for s in grid] or [(variant, None)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=6, help="probe episodes per task and cell")
    parser.add_argument("--seed", type=int, default=seeds.SAMPLES["rectifier_probes"].first)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--out", default="benchmarks/results/rectifier_probes.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    started, tasks = time.time(), tuple(args.tasks.split(","))
    torch.set_num_threads(1)  # one thread, like every worker (the timings are per core)
    cv2.setNumThreads(1)
    policy = load_policy(args.policy)
    view = fit_view(policy, tasks, ViewConfig(min_gain=0.0, min_explained=0.0))
    images = {}
    for i, (variant, strength) in enumerate(cells()):
        images[variant, strength] = first_images(tasks, policy, variant, args.seed, args.episodes, strength)
        print(f"rendered {i + 1}/{len(cells())} {variant} {strength}", flush=True)

    def calibrate_all(rectifier) -> tuple[dict, float]:
        """{(variant, strength): [(task, seed, camera, fix or None), ...]} and the seconds per call."""
        found: dict = defaultdict(list)
        spent, calls = 0.0, 0
        for key, shots in images.items():
            for (task, s), shot in shots.items():
                t0 = time.perf_counter()
                fixes = rectifier.calibrate(task, shot)
                spent, calls = spent + time.perf_counter() - t0, calls + 1
                found[key] += [(task, s, c, fixes.get(c)) for c in rectifier.config.watched]
        return found, spent / calls

    loose, seconds = calibrate_all(view)
    rows = {}
    for (variant, strength), found in loose.items():
        kept = defaultdict(list)
        for _, _, _, fix in found:
            for kind, gain in fix.gains if fix else ():
                label = f"blur/{fix.blur.kind}" if kind == "blur" else kind
                kept[label].append(gain)
        rows[f"{variant}@{strength}"] = {
            "variant": variant,
            "strength": strength,
            "images": len(found),
            "kept": {k: summary(g, len(found)) for k, g in kept.items()},
        }
    nominal_gains = [g for *_, fix in loose["nominal", None] if fix for _, g in fix.gains]
    top = max(nominal_gains, default=0.0)
    safe = [c for c in GAIN_CANDIDATES if c > 2 * top]  # a margin of 2 over every nominal gain
    min_gain = ViewConfig.min_gain
    if min_gain not in safe:
        raise SystemExit(f"a nominal first image gained {top:.3f}: min_gain {min_gain} keeps no margin of 2")
    chosen_cfg = dataclasses.replace(view.config, min_gain=min_gain, min_explained=ViewConfig.min_explained)
    chosen = copy.copy(view)  # the same references, the chosen test
    chosen.config = chosen_cfg
    strict, strict_seconds = calibrate_all(chosen)
    for (variant, strength), found in strict.items():
        rows[f"{variant}@{strength}"]["chosen_rectified"] = sum(f is not None for *_, f in found) / len(found)
        rows[f"{variant}@{strength}"]["chosen_kinds"] = sorted(
            {k for *_, f in found if f for k, _ in f.gains}
        )
    # restoring one blurred image: the hand-written Wiener filter against skimage's, same PSF
    from skimage.restoration import wiener as skimage_wiener

    image = next(iter(images["defocus_blur/continuous", 16.0].values()))["corner"]
    blur = Blur("disk", 16.0)  # skimage takes a kernel no larger than the image
    t0 = time.perf_counter()
    for _ in range(20):
        wiener_deconvolve(image, blur, 1e-3)
    ours_ms = (time.perf_counter() - t0) / 20 * 1000
    t0 = time.perf_counter()
    for _ in range(5):
        [skimage_wiener(image[..., c] / 255.0, blur.kernel(), 1e-3, clip=False) for c in range(3)]
    skimage_ms = (time.perf_counter() - t0) / 5 * 1000
    result = {
        "policy": args.policy,
        "seed": args.seed,
        "episodes_per_task": args.episodes,
        "tasks": list(tasks),
        "cameras": list(view.config.watched),
        "nominal_gain_max": top,
        "gain_candidates": list(GAIN_CANDIDATES),
        "safe_min_gains": safe,
        "chosen": {"min_gain": min_gain, "min_explained": chosen_cfg.min_explained},
        "calibrate_s": {"loose": seconds, "chosen": strict_seconds},
        "wiener_ms": {"vlashield": ours_ms, "skimage": skimage_ms},
        "rows": rows,
        "wall_s": time.time() - started,
    }
    result["code"] = code
    write_json(args.out, result)
    for name, row in rows.items():
        kinds = ", ".join(
            f"{k} {v['share']:.2f} (gain {v['gain_median']:.2f})" for k, v in row["kept"].items()
        )
        print(f"{name:40s} chosen {row['chosen_rectified']:.2f}  loose: {kinds}")
    print(f"nominal gain max {top:.3f} -> min_gain {min_gain}; calibrate {seconds:.2f} s")
    print(f"wiener {ours_ms:.2f} ms vs skimage {skimage_ms:.1f} ms")


if __name__ == "__main__":
    main()
