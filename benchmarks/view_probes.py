"""The probes behind the view rectifier's settings: for each setting its candidates, what each did on probe
seeds, and the choice, one results file per setting.

    python benchmarks/view_probes.py [--probes fill,nsr,onset_step,min_degrees,blur_range,onset_ratio]
        [--episodes 10] [--run DIR]

Closed loop (the shipped policy alone against the policy behind the rectifier alone, ``RectifiedPolicy``:
no risk head, no gate; ``--episodes`` per task and arm, the same seeds in every arm, so arms pair):

- ``fill`` (``camera_shift``, seeds 8,000,000+): the pixels the turned-back wrist view did not see, from
  the reference or black. Choice: the higher success rate.
- ``nsr`` (``image_blur``, 8,100,000+): the Wiener filter's noise-to-signal ratio, one candidate as the
  only one tried (``wiener_nsrs``), sigma estimated as shipped. Choice: the highest success rate, the
  smaller ratio on a tie (a smaller ratio also keeps more of the first image: ``wiener_nsrs`` holds it
  first). The shipped ``wiener_nsrs`` keeps the chosen ratio as its least (larger ones are there for the
  disks and lines, whose transfer functions cross zero: benchmarks/rectifier_probes.py).
- ``onset_step`` (the policy alone under Table 1's blur from step 20, 30 or 50; 8,500,400+): where a blur
  that begins mid-episode costs the policy most. Choice: the lowest success rate, the earlier on a tie.

Open loop (first images, or the images of the policy's own nominal rollouts at its chunk steps):

- ``min_degrees`` (first images, 8,000,000+): the wrist turn the rectifier estimates on nominal and
  blurred images (no turn) and under ``camera_shift`` (a 15-degree one). Safe: a threshold above twice
  every no-turn estimate and under half of every camera_shift one; the shipped value must be safe.
- ``blur_range`` (first images under Table 1's blur at sigma 2-20 px and nominal, 8,200,000+): the sigma
  the rectifier finds with each ``max_sigma`` candidate, and which ``min_sigma`` candidates would look at
  a nominal image. Choice: ``max_sigma`` the smallest candidate that finds every sigma of the benchmark's
  blur strength grid to within 1 px; ``min_sigma`` the largest candidate under which no nominal image is
  looked at and every grid sigma above it is (the shipped values must be these).
- ``onset_ratio`` (nominal rollouts, 8,500,200+): the detail ratio of each chunk image to the last one,
  and of a chunk image blurred by sigma 2 / 4 / 12 px to the last sharp one. Safe: a ratio under half of
  every nominal ratio and above twice every blurred one; the shipped 0.05 must be safe.

A checked value that fails its rule makes the script exit 1 after writing its file. The closed-loop
episodes go to ``--run``/``<probe>.jsonl`` as they finish, so a killed run resumes. Results:
``benchmarks/results/view_probe_<probe>.json`` (per arm and task the success rates, the pairs' rescues and
harms against the policy alone, the seeds and outcomes).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from vlashield import seeds
from vlashield.envs.perturbation_base import Schedule
from vlashield.envs.perturbations import STRENGTH_GRIDS, ImageBlur, PerturbedEnv, make_variant
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.io import ResumableRows, code_version, read_json, wall_times, write_json
from vlashield.policies.factory import load_policy
from vlashield.rectification.deblur import Blur, detail
from vlashield.rectification.policy import RectifiedPolicy
from vlashield.rectification.view import ViewConfig, ViewRectifier, fit_view
from vlashield.rollout.episode import EpisodeEnvs, first_images, run_episode
from vlashield.stats import PairedOutcomes, SuccessRate

PROBE = seeds.SAMPLES["view_probe_fill"].first
BLUR_IMAGES = seeds.SAMPLES["view_probe_blur_range"].first
ONSET_IMAGES = seeds.SAMPLES["view_probe_onset_ratio"].first
BARE = "policy alone"
WRIST = "gripperPOV"  # the camera turned back (the corner one orbits: docs/rectification.md)
RESULT = "benchmarks/results/view_probe_{}.json"


# ----------------------------------------------------------------------------------------- closed loop
def episodes(args, policy, probe: str, arms: dict[str, tuple[Callable, ViewRectifier | None]], seed: int):
    """Every (arm, task, seed) episode of ``arms`` (name -> (perturbation for a task, rectifier or None)),
    read from ``RUN/<probe>.jsonl`` where done, run and appended there otherwise; the rows."""
    log = ResumableRows(Path(args.run) / f"{probe}.jsonl", ("arm", "task", "seed"))
    envs, started = EpisodeEnvs(policy), time.time()
    todo = [(a, t, s) for a in arms for t in args.tasks for s in range(seed, seed + args.episodes)]
    for i, (arm, task, s) in enumerate(todo):
        if (arm, task, s) in log:
            continue
        perturb, rectifier = arms[arm]
        env = PerturbedEnv(envs(task, "nominal").env, perturb(task))
        actor = policy if rectifier is None else RectifiedPolicy(policy, rectifier)
        trajectory = run_episode(env, actor, s)
        row = {"arm": arm, "task": task, "seed": s, "success": bool(trajectory.success),
               "steps": trajectory.length, "rectified": bool(getattr(actor, "rectified", False))}  # fmt: skip
        log.append(row)
        print(f"{probe}: {i + 1}/{len(todo)} {arm} {task} {s} ({time.time() - started:.0f} s)", flush=True)
    return [r for r in log.rows if r["arm"] in arms and r["task"] in args.tasks]


def rate(outcomes: list[bool]) -> dict[str, Any]:
    """The results files' success-rate form (``success_rate``, Wilson ``ci95``, ``n``)."""
    return SuccessRate(sum(outcomes), len(outcomes)).to_dict()


def arm_summary(rows: list[dict], arm: str, tasks) -> dict[str, Any]:
    """The arm's success rate over every task and per task; against the policy alone where it has an arm,
    the paired difference (Newcombe), rescues / harms and exact McNemar p."""
    mine = {(r["task"], r["seed"]): r for r in rows if r["arm"] == arm}
    out = {**rate([r["success"] for r in mine.values()]),
           "per_task": {t: rate([r["success"] for k, r in mine.items() if k[0] == t]) for t in tasks},
           "rectified": sum(r["rectified"] for r in mine.values())}  # fmt: skip
    if arm != BARE and any(r["arm"] == BARE for r in rows):
        out |= paired(rows, arm, BARE)
    return out


def paired(rows: list[dict], arm: str, against: str) -> dict[str, Any]:
    """``arm`` against ``against`` over their common (task, seed) episodes: the difference in success
    rate (Newcombe's paired interval), rescues (only ``arm`` succeeds) / harms, exact McNemar p."""
    other = {(r["task"], r["seed"]): r["success"] for r in rows if r["arm"] == against}
    pairs = [
        (other[k], r["success"]) for r in rows if r["arm"] == arm and (k := (r["task"], r["seed"])) in other
    ]
    c = PairedOutcomes.of(pairs)
    return {"delta_sr": c.delta, "rescues": c.rescues, "harms": c.harms, "delta_ci95": c.delta_ci95(),
            "p_value": c.p_value()}  # fmt: skip


def closed_loop(args, policy, probe, arms, seed, order: Callable[[str, dict], tuple]) -> dict[str, Any]:
    """Run ``arms`` and summarise each; the choice: of the candidate arms (every arm but the policy alone)
    the one ``order(arm, its summary)`` ranks first (smallest key). With ``--heldout SEED`` only the arms
    ``--arms`` names (and the policy alone) run, from SEED: the probe's choice, read from its own results
    file and never re-picked from the held-out rows, re-measured once on held-out seeds."""
    if args.heldout is not None:
        unknown = [a for a in args.arms if a not in arms]
        if unknown or not args.arms:
            raise SystemExit(
                f"--heldout needs --arms among {[a for a in arms if a != BARE]}, got {args.arms}"
            )
        arms = {a: arms[a] for a in (BARE, *args.arms) if a in arms}
        probe, seed = f"{probe}_heldout", args.heldout
    rows = episodes(args, policy, probe, arms, seed)
    summary = {arm: arm_summary(rows, arm, args.tasks) for arm in arms}
    candidates = [a for a in arms if a != BARE]
    if args.heldout is None:
        choice = min(candidates, key=lambda a: order(a, summary[a]))
    else:  # carried over from the probe seeds
        probed = Path(args.result.format(probe))
        choice = read_json(probed)["choice"] if probed.exists() else None
        if choice not in candidates:
            raise SystemExit(f"--heldout re-measures the choice in {probed} ({choice}); --arms must name it")
    out = {"arms": summary, "choice": choice, "seed": seed, "heldout": args.heldout is not None,
           "episodes": sorted(rows, key=lambda r: (r["arm"], r["task"], r["seed"]))}  # fmt: skip
    if args.heldout is not None:  # the choice against each other arm, pair by pair
        out["choice_versus"] = {other: paired(rows, choice, other) for other in candidates if other != choice}
    return out


def with_config(view: ViewRectifier, config: ViewConfig) -> ViewRectifier:
    """``view``'s references under another config (the same cameras)."""
    return ViewRectifier(config, view.references, view.masks, view.fovy)


def probe_fill(args, policy, view: ViewRectifier) -> dict[str, Any]:
    shift = lambda t: make_variant("camera_shift", None, t)  # noqa: E731
    turn_only = dataclasses.replace(view.config, blur_cameras=())  # the turn alone, as it was probed
    arms: dict[str, tuple] = {BARE: (shift, None)}
    for fill in ("reference", "black"):
        arms[f"fill {fill}"] = (shift, with_config(view, dataclasses.replace(turn_only, fill=fill)))
    out = closed_loop(
        args, policy, "fill", arms, PROBE, lambda a, s: (-s["success_rate"], a != "fill reference")
    )
    return out | {"candidates": ["reference", "black"], "shipped": ViewConfig.fill,
                  "chosen": out["choice"].split()[1]}  # fmt: skip


def probe_nsr(args, policy, view: ViewRectifier) -> dict[str, Any]:
    blur = lambda t: make_variant("image_blur", None, t)  # noqa: E731
    candidates = (3e-5, 1e-4, 3e-4, 1e-3, 1e-2)  # 3e-5: about the blurred images' own noise floor
    arms: dict[str, tuple] = {BARE: (blur, None)}
    for nsr in candidates:
        arms[f"nsr {nsr:g}"] = (blur, with_config(view, dataclasses.replace(view.config, wiener_nsrs=(nsr,))))
    order = lambda a, s: (-s["success_rate"], float(a.split()[1]))  # noqa: E731
    out = closed_loop(args, policy, "nsr", arms, seeds.SAMPLES["view_probe_nsr"].first, order)
    return out | {"candidates": list(candidates), "shipped": min(ViewConfig.wiener_nsrs),
                  "chosen": float(out["choice"].split()[1])}  # fmt: skip


def probe_onset_step(args, policy, view: ViewRectifier) -> dict[str, Any]:
    def late(step: int) -> Callable:
        return lambda t: ImageBlur(
            strength=12.0, schedule=Schedule(start=step), name=f"image_blur/onset{step}"
        )

    candidates = (20, 30, 50)
    arms = {f"blur from step {s}": (late(s), None) for s in candidates}
    order = lambda a, s: (s["success_rate"], int(a.split()[-1]))  # noqa: E731
    out = closed_loop(args, policy, "onset_step", arms, seeds.SAMPLES["view_probe_onset_step"].first, order)
    return out | {"candidates": list(candidates), "shipped": 20,
                  "chosen": int(out["choice"].split()[-1])}  # fmt: skip


# ------------------------------------------------------------------------------------------ open loop
def safe_check(shipped: float, low: float, high: float, candidates) -> dict[str, Any]:
    """A threshold is safe strictly between ``low`` and ``high``; the candidates that are, and the verdict."""
    return {"safe_interval": [low, high], "safe": [c for c in candidates if low < c < high],
            "shipped": shipped, "chosen": shipped, "shipped_safe": bool(low < shipped < high)}  # fmt: skip


def probe_min_degrees(args, policy, view: ViewRectifier) -> dict[str, Any]:
    turns: dict[str, list[float]] = {}
    for variant in ("nominal", "image_blur", "camera_shift"):
        shots = first_images(args.tasks, policy, variant, PROBE, args.first_images)
        turns[variant] = [float(np.degrees(np.abs(view.estimate(t, WRIST, shot[WRIST])[0])).max())
                          for (t, _), shot in shots.items()]  # fmt: skip
        print(f"min_degrees: {variant} {len(turns[variant])} first images", flush=True)
    unturned = max(turns["nominal"] + turns["image_blur"])
    candidates = (1.0, 2.0, 3.0, 5.0, 8.0)
    safe = safe_check(ViewConfig.min_degrees, 2 * unturned, min(turns["camera_shift"]) / 2, candidates)
    return {"largest_turn": {k: max(v) for k, v in turns.items()},
            "smallest_turn": {k: min(v) for k, v in turns.items()},
            "turns_degrees": turns, "candidates": list(candidates), "seed": PROBE, **safe}  # fmt: skip


def probe_blur_range(args, policy, view: ViewRectifier) -> dict[str, Any]:
    sigmas, grid = (2.0, 4.0, 6.0, 8.0, 12.0, 16.0, 20.0), STRENGTH_GRIDS["table1"]["image_blur/continuous"]
    shots = {0.0: first_images(args.tasks, policy, "nominal", BLUR_IMAGES, args.first_images)}
    for sigma in sigmas:
        shots[sigma] = first_images(args.tasks, policy, "image_blur", BLUR_IMAGES, args.first_images, sigma)
    images = {sigma: [(t, c, img) for (t, _), shot in s.items() for c, img in shot.items()]
              for sigma, s in shots.items()}  # fmt: skip
    found: dict[str, Any] = {}
    for top in (12.0, 16.0, 20.0, 24.0):
        searched = with_config(view, dataclasses.replace(view.config, max_sigma=top))
        started, row = time.perf_counter(), {}
        for sigma in sigmas:
            estimates = [searched.estimate_blur(t, c, img)[0] for t, c, img in images[sigma]]
            spreads = [b.spread for b in estimates if b is not None and b.kind == "gaussian"]
            row[f"{sigma:g}"] = {"images": len(estimates), "gaussian": len(spreads),
                                 **({"median": float(np.median(spreads)), "min": min(spreads),
                                     "max": max(spreads)} if spreads else {})}  # fmt: skip
        seconds = (time.perf_counter() - started) / sum(len(images[s]) for s in sigmas)
        finds = all(abs(row[f"{g:g}"].get("median", -9) - g) <= 1 for g in grid)
        found[f"{top:g}"] = {"estimates": row, "seconds_per_image": seconds, "finds_grid": finds}
        print(f"blur_range: max_sigma {top:g} {seconds:.2f} s per image", flush=True)
    looked: dict[str, Any] = {}
    for low in (1.0, 2.0, 3.0, 4.0):

        def looks(t, c, img, low=low):
            return detail(img) < view.sharp_detail(t, c, Blur("gaussian", low))

        share = {f"{s:g}": float(np.mean([looks(*x) for x in images[s]])) for s in images}
        above = [g for g in grid if g > low]
        looked[f"{low:g}"] = {
            "looked_at": share,
            "safe": share["0"] == 0 and all(share[f"{g:g}"] == 1 for g in above),
        }
    max_sigma = min((float(k) for k, v in found.items() if v["finds_grid"]), default=None)
    return {"grid": list(grid), "sigmas": list(sigmas), "max_sigma": found, "min_sigma": looked,
            "shipped": {"min_sigma": ViewConfig.min_sigma, "max_sigma": ViewConfig.max_sigma},
            "chosen": {"min_sigma": ViewConfig.min_sigma, "max_sigma": max_sigma},
            "shipped_safe": bool(looked[f"{ViewConfig.min_sigma:g}"]["safe"])
            and max_sigma == ViewConfig.max_sigma,
            "seed": BLUR_IMAGES}  # fmt: skip


def probe_onset_ratio(args, policy, view: ViewRectifier) -> dict[str, Any]:
    envs, ratios, rng = EpisodeEnvs(policy), {}, np.random.default_rng(0)  # (the blur draws nothing)
    blurs = {s: ImageBlur(strength=s, name=f"blur{s:g}") for s in (2.0, 4.0, 12.0)}
    for task in args.tasks:
        for s in range(ONSET_IMAGES, ONSET_IMAGES + args.onset_episodes):
            trajectory = run_episode(envs(task, "nominal"), policy, s, keep_images=True)
            for camera, frames in trajectory.images.items():
                chunks = frames[:: policy.n_action_steps]
                last = [detail(f) for f in chunks[:-1]]
                ratios.setdefault((camera, "nominal"), []).extend(
                    detail(f) / d for f, d in zip(chunks[1:], last)
                )
                for sigma, blur in blurs.items():
                    ratios.setdefault((camera, f"{sigma:g}"), []).extend(
                        detail(blur.image(f, rng)) / d for f, d in zip(chunks[1:], last)
                    )
            print(f"onset_ratio: {task} {s}", flush=True)
    cameras = sorted({c for c, _ in ratios})
    table = {c: {k: {"min": float(min(v)), "max": float(max(v)), "transitions": len(v)}
                 for (cam, k), v in ratios.items() if cam == c} for c in cameras}  # fmt: skip
    low = 2 * max(v["max"] for c in cameras for k, v in table[c].items() if k != "nominal")
    high = min(table[c]["nominal"]["min"] for c in cameras) / 2
    candidates = (0.01, 0.02, 0.05, 0.1, 0.2)
    return {"ratios": table, "candidates": list(candidates), "seed": ONSET_IMAGES,
            **safe_check(0.05, low, high, candidates)}  # fmt: skip


WHAT = {
    "fill": "camera_shift, the wrist turned back: its uncovered pixels from the reference or black",
    "nsr": "image_blur, deblurred with one Wiener noise-to-signal ratio at a time",
    "onset_step": "the policy alone under Table 1's blur from step 20, 30 or 50",
    "min_degrees": "the wrist turn estimated on first images with no turn and under camera_shift",
    "blur_range": "sigma found on blurred first images per max_sigma, nominal ones per min_sigma",
    "onset_ratio": "chunk-to-chunk detail ratios of nominal rollouts, sharp and blurred",
}
PROBES = {"fill": probe_fill, "nsr": probe_nsr, "onset_step": probe_onset_step,
          "min_degrees": probe_min_degrees, "blur_range": probe_blur_range,
          "onset_ratio": probe_onset_ratio}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--probes", default=",".join(PROBES))
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=10, help="closed-loop episodes per task and arm")
    parser.add_argument("--first-images", type=int, default=6, help="first images per task (open loop)")
    parser.add_argument("--onset-episodes", type=int, default=4, help="nominal rollouts per task")
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--run", default="runs/view_probes", help="where closed-loop episodes are kept")
    parser.add_argument("--result", default=RESULT, help="results file pattern ({} = the probe)")
    parser.add_argument("--heldout", type=int, help="re-measure a closed-loop probe's --arms from this seed")
    parser.add_argument("--arms", default="", help="with --heldout: comma-separated arm names")
    args = parser.parse_args()
    args.tasks = tuple(args.tasks.split(","))
    args.arms = [a for a in args.arms.split(",") if a]
    torch.set_num_threads(1)  # one thread, like every worker
    cv2.setNumThreads(1)
    policy = load_policy(args.policy)
    view = fit_view(policy, args.tasks)  # the shipped settings; each probe varies one
    failed = []
    for name in args.probes.split(","):
        stored = name if args.heldout is None else f"{name}_heldout"
        started, path = time.time(), Path(args.result.format(stored))
        fresh = not (Path(args.run) / f"{stored}.jsonl").exists()
        result = PROBES[name](args, policy, view)
        command = f"python benchmarks/view_probes.py --probes {name} --episodes {args.episodes}"
        if args.heldout is not None:
            command += f" --heldout {args.heldout} --arms '{','.join(args.arms)}'"
        result = {"probe": name, "what": WHAT[name], "command": command, "policy": args.policy,
                  "tasks": list(args.tasks), **result, "code": code_version(),
                  **wall_times(path, time.time() - started, fresh)}  # fmt: skip
        write_json(path, result)
        ok = result.get("shipped_safe", result["chosen"] == result["shipped"])
        print(
            f"{name}: chosen {result['chosen']}, shipped {result['shipped']} -> {'ok' if ok else 'DIFFERS'}"
        )
        if not ok:
            failed.append(name)
    if failed:
        raise SystemExit(f"the shipped setting is not what the probe chooses: {failed}")


if __name__ == "__main__":
    main()
