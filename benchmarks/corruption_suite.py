"""The view rectifier on corruptions it was not built for: the corruption suite, closed loop, paired against
the policy alone on held-out seeds, with the ceiling a perfect rectifier would reach.

    python benchmarks/corruption_suite.py --shield SHIELD --out DIR [--episodes 20]
        [--eval-seed 6900000] [--families nominal,brightness/continuous,...] [--workers 2]
    python benchmarks/corruption_suite.py --summarise-only --out DIR [--also DIR2 ...] [--families ...]

SHIELD: a shield folder without view rectification. ``fit_view`` (its defaults: the settings checked on
probe seeds by benchmarks/rectifier_probes.py, references from nominal first images at seeds 9,000,000+)
is added to it (``DIR/view/shield``), and that shield is evaluated on every family of ``--families`` one
after another (``DIR/<family>/``, base arms shared through ``DIR/base_pairs.jsonl``; a killed run
resumes): by default nominal, Table 1's blur, camera shift and action noise, and the corruption suite at
the strengths ``vlashield.envs.perturbations.CORRUPTION_VARIANTS`` holds (chosen by
benchmarks/perturbation_strengths.py --suite corruptions on tuning seeds). To see the rectifier alone,
give a SHIELD whose gate never engages (persistence 10^6, no stall rule): then the policy alone and the
policy with the rectifier are the two arms. ``--summarise-only`` evaluates nothing and summarises the
families found in DIR and the ``--also`` folders (the first folder holding a family gives its pairs), so
runs made with different pair counts are reported together, each family with its own ``n``.

The ceiling: what the policy does at the same seeds with the corruption taken away (a rectifier that gave
back the nominal images exactly): the nominal family's base arm for an image corruption, action noise's
for blur with action noise, Gaussian noise's for dim light with noise, at each pair's (task, seed); the
headroom is the ceiling's SR minus the base's. (The expert handing over reads the state, which no image
corruption touches: its ceiling is the expert's own success, 1.00 on every task here,
benchmarks/results/corruption_strengths.json.)

Per family: Delta SR with Newcombe's interval, exact McNemar p, rescues / harms, pairs rectified and what
was kept (light, noise, blur by kind, turn) or left out, ms per control step, per task rows. The pairs
behind every row go to ``benchmarks/results/corruption_suite_pairs.jsonl`` (task, family, seed, both
outcomes, what the rectifier kept). ``benchmarks/results/corruption_suite.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from vlashield import seeds
from vlashield.config import config_to_dict
from vlashield.envs.perturbations import CORRUPTION_VARIANTS
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.evaluation.closed_loop import (
    PAIRS,
    ClosedLoopConfig,
    closed_loop_rows,
    evaluate_shield,
    pair_outcomes,
)
from vlashield.io import code_version, read_jsonl, wall_times, write_json, write_jsonl
from vlashield.policies.factory import load_policy
from vlashield.rectification.view import ViewRectifier, fit_summary, fit_view
from vlashield.shield import load_shield, with_view

FAMILIES = ("nominal", "image_blur", "camera_shift", "action_noise", *CORRUPTION_VARIANTS)
# the family whose base arm, at the same seeds, is a corruption's ceiling (the corruption taken away)
CLEAN = {
    "combined/defocus_blur+action_noise": "action_noise",
    "combined/dim_light+gaussian_noise": "gaussian_noise/continuous",
    "action_noise": None,
    "nominal": None,
}
KEYS = ("n", "shield_sr", "base_sr", "delta_sr", "delta_ci95", "rescues", "harms", "p_value", "rectified",
        "fpr", "trigger_rate", "ms_per_step")  # fmt: skip


def kept(pairs: list[dict]) -> dict[str, int]:
    """Pairs in which the rectifier kept each correction (a blur by its kind: ``blur/disk``), any camera."""
    counts: Counter = Counter()
    for pair in pairs:
        found = set()
        for record in pair.get("view", ()):  # {"t": step, camera: CameraFix.describe(), ...}
            for camera, fix in record.items():
                if camera == "t":
                    continue
                found |= {f"blur/{fix['blur'].split()[0]}" if k == "blur" else k for k in fix if k != "gains"}
        counts.update(found)
    return dict(counts)


def folder(out: Path, family: str) -> Path:
    return out / family.replace("/", "_")


def evaluate_families(args, tasks: tuple[str, ...], families: list[str]) -> None:
    """Each family's pairs into ``OUT/<family>/`` (resumable), the view shield fitted once."""
    out = Path(args.out)
    policy = load_policy(args.policy)
    view_dir = out / "view" / "shield"
    if load_shield(args.shield, policy).view is not None:
        raise SystemExit(f"{args.shield} rectifies views already: pass the shield without it")
    if not (view_dir / "shield.json").exists():
        with_view(args.shield, fit_view(policy, tasks), view_dir, policy)
    cfg = ClosedLoopConfig(policy=args.policy, tasks=tasks, episodes=args.episodes, seed=args.eval_seed)
    for i, family in enumerate(families):
        t0 = time.time()
        report = evaluate_shield(
            view_dir,
            dataclasses.replace(cfg, families=(family,)),
            folder(out, family),
            workers=args.workers,
            base_cache=out / "base_pairs.jsonl",
            progress=lambda d, t, f=family, t0=t0: print(
                f"{f}: {d}/{t} ({time.time() - t0:.0f} s)", flush=True
            ),
        )
        row = next(r for r in report["rows"] if r["task"] == "all")
        print(f"[{i + 1}/{len(families)}] {family}: {row['base_sr']:.2f} -> {row['shield_sr']:.2f}, "
              f"{row['delta_sr']:+.2f} {row['delta_ci95']}, {row['rescues']} / {row['harms']}, "
              f"rectified {row['rectified']}", flush=True)  # fmt: skip


def summarise(runs: list[Path], families: list[str]) -> dict:
    """Per family (its pairs from the first run folder that holds them): the rows, what the rectifier
    kept and left out, the ceiling at the same pairs' seeds and the share of the headroom won."""
    pairs = {}
    for family in families:
        found = [r for r in runs if (folder(r, family) / PAIRS).exists()]
        if found:
            pairs[family] = (found[0], list(read_jsonl(folder(found[0], family) / PAIRS)))
    clean_success = {  # (family, task, seed) -> the base arm's success, for every family evaluated
        (f, p["task"], p["seed"]): p["base"]["success"] for f, (_, ps) in pairs.items() for p in ps
    }
    out = {}
    for family, (run, ps) in pairs.items():
        rows = {r["task"]: {k: r[k] for k in KEYS} for r in closed_loop_rows(ps)}
        row = rows["all"]
        clean = CLEAN.get(family, "nominal")
        seen = [clean_success.get((clean, p["task"], p["seed"])) for p in ps] if clean else []
        ceiling = float(np.mean(seen)) if seen and None not in seen else None
        headroom = None if ceiling is None else ceiling - row["base_sr"]
        out[family] = {
            **row,
            "pairs_from": run.name,
            "per_task": {t: r for t, r in rows.items() if t != "all"},
            "kept": kept(ps),
            "abstained": dict(Counter(n.split(":")[0] for p in ps
                                      for notes in p.get("view_abstained", {}).values() for n in notes)),
            "ceiling_sr": ceiling,
            "headroom": headroom,
            "share_of_headroom": None if not headroom or headroom <= 0 else row["delta_sr"] / headroom,
        }  # fmt: skip
    return {"families": out, "pairs": {f: ps for f, (_, ps) in pairs.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--shield", help="the shield folder to add the view rectifier to")
    parser.add_argument("--out", required=True, help="the run folder the evaluations go to")
    parser.add_argument(
        "--also", nargs="*", default=[], help="more run folders whose families are summarised"
    )
    parser.add_argument(
        "--summarise-only", action="store_true", help="evaluate nothing; summarise the folders"
    )
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation pairs per task and family")
    parser.add_argument("--eval-seed", type=int, default=seeds.SAMPLES["corruption_suite"].first)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--result", default="benchmarks/results/corruption_suite.json")
    args = parser.parse_args()
    started, tasks, families = time.time(), tuple(args.tasks.split(",")), args.families.split(",")
    fresh = not args.summarise_only and not Path(args.out).exists()  # nothing to resume or summarise
    if not args.summarise_only:
        if not args.shield:
            raise SystemExit("--shield is needed to evaluate (or pass --summarise-only)")
        evaluate_families(args, tasks, families)
    runs = [Path(args.out), *map(Path, args.also)]
    summary = summarise(runs, families)
    result_families = summary["families"]
    below = [f for f, r in result_families.items() if f != "nominal" and r["base_sr"] < 0.8]
    never_worse = {
        f: r["harms"] <= max(1, r["rescues"] / 4) and r["delta_ci95"][1] >= 0
        for f, r in result_families.items()
    }
    targets = {
        "never_worse_every_family": all(never_worse.values()),
        "nominal_never_rectified_of_100": result_families.get("nominal", {}).get("rectified") == 0
        and result_families["nominal"]["n"] >= 100,
        "mean_delta_below_0.8_ge_0.15": bool(below)
        and float(np.mean([result_families[f]["delta_sr"] for f in below])) >= 0.15,
        "half_headroom_each_below_0.8": {
            f: (result_families[f]["share_of_headroom"] or 0) >= 0.5 for f in below
        },
        "image_blur_ge_0.40": result_families.get("image_blur", {}).get("delta_sr", 0) >= 0.40,
        "camera_shift_ge_0.20": result_families.get("camera_shift", {}).get("delta_sr", 0) >= 0.20,
        "at_least_20_pairs_per_task": all(r["n"] >= 20 * len(tasks) for r in result_families.values()),
    }
    pairs = pair_outcomes([p for ps in summary["pairs"].values() for p in ps])
    write_jsonl(Path(args.result).with_name("corruption_suite_pairs.jsonl"), pairs)
    view = ViewRectifier.from_pretrained(Path(args.out) / "view" / "shield")
    result = {
        "what": "SHIELD + the view rectifier, paired against the policy alone on held-out seeds; command: "
        + " ".join(
            [
                "python benchmarks/corruption_suite.py",
                *(Path(a).name if "/" in a else a for a in sys.argv[1:]),
            ]
        ),
        "seeds": {"first": args.eval_seed, "tasks": list(tasks)},
        "shield": Path(args.shield).name if args.shield else None,  # folder names only: no machine paths
        "view_fit": {"config": config_to_dict(view.config), "mask_kept": fit_summary(view)},
        "variants": {f: config_to_dict(v) for f, v in CORRUPTION_VARIANTS.items() if f in families},
        "families": result_families,
        "below_0.8": below,
        "never_worse": never_worse,
        "targets": targets,
        **wall_times(args.result, time.time() - started, fresh),
        "code": code_version(),
    }
    write_json(Path(args.result), result)
    print(targets)


if __name__ == "__main__":
    main()
