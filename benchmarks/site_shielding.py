"""Closed loop: shielding at the action expert, at the vision encoder, or at the site a
failure-domain router names, on the same pairs of held-out seeds.

    python benchmarks/site_shielding.py --data DATA --work WORK --out OUT [--episodes 4]
        [--eval-seed 6200000] [--families ...] [--arms expert,vision,routed] [--workers 2]

DATA: a split collection with expert and vision sites (the ``vision`` preset); WORK: the folder
``benchmarks/vision_sites.py`` wrote, with a copy of DATA's Phase 1 run per correction site
(``WORK/expert.layer.8``, ``WORK/vision.out``: the same risk head, a corrector and flows at that site).

Three shields with the paper-faithful gate and the residual (``tune-shield``'s ``paper`` candidate,
settings from the run's validation data), differing only in where the residual is written:

``expert``   at ``expert.layer.8`` (the Phase 2 injection site)
``vision``   at ``vision.out`` (the vision encoder's output)
``routed``   ``vla-shield route-shield``: a :class:`~vlashield.shield.routing.DomainRouter` fit on DATA's
             train split, C and site set on val, sends each entry to ``expert`` or ``vision``

Each is evaluated paired against the base policy (``evaluate_shield``, base arms shared) on seeds
``--eval-seed``+, ``--episodes`` pairs per task and family: per family Delta SR with Newcombe's interval,
exact McNemar p, per-step FPR, calls and ms per step, and the routed shield's entries per domain.
``benchmarks/results/site_shielding.json``.

Targets: on the vision-upstream families (image_blur, camera_shift) Delta SR >= +0.05 with
vision-site shielding, or a measured account of why the value there is zero (benchmarks/vision_sites.py:
the rescue test and conceptor mass at vision sites); over all perturbed families mean Delta SR >= +0.10 at
per-step FPR <= 0.05.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from vlashield import seeds
from vlashield.envs.perturbations import FAMILIES, VISION_UPSTREAM
from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
from vlashield.evaluation.tuning import candidate_configs
from vlashield.io import code_version, wall_times, write_json
from vlashield.policies.factory import load_policy
from vlashield.rollout.dataset import RolloutDataset
from vlashield.shield import RouterConfig, build_shield, route_shield, save_shield
from vlashield.shield.routing import fit_router

UPSTREAM = tuple(f for f, p in FAMILIES.items() if p.stage == VISION_UPSTREAM)
KEYS = ("n", "shield_sr", "base_sr", "delta_sr", "delta_ci95", "rescues", "harms", "p_value", "fpr",
        "trigger_rate", "policy_calls_per_step", "ms_per_step", "routed")  # fmt: skip


def build_arms(data: Path, work: Path, out: Path, policy) -> dict:
    """The three shield folders under OUT, and the router's validation figures."""
    dataset = RolloutDataset(data)
    expert_run, vision_run = work / "expert.layer.8", work / "vision.out"
    config = candidate_configs(expert_run, dataset, ("paper",))["paper"]
    for name, run in (("expert", expert_run), ("vision", vision_run)):
        save_shield(build_shield(run, policy, config), out / name / "shield", run)
    routes = {"action_expert": "expert.layer.8", "vision_upstream": "vision.out"}
    router, figures = fit_router(dataset, RouterConfig(routes=routes))
    route_shield(out / "expert" / "shield", router, vision_run, out / "routed" / "shield", policy)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--work", required=True, help="benchmarks/vision_sites.py's work folder")
    parser.add_argument("--out", required=True, help="shields and pairs")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--episodes", type=int, default=4, help="pairs per task and family")
    parser.add_argument("--eval-seed", type=int, default=seeds.SAMPLES["site_shielding"].first)
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--arms", default="expert,vision,routed", help="which of the three to evaluate")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--result", default="benchmarks/results/site_shielding.json")
    args = parser.parse_args()
    started, out = time.time(), Path(args.out)
    fresh = not out.exists()  # no arms or pairs to resume from
    router = build_arms(Path(args.data), Path(args.work), out, load_policy(args.policy))
    print(json.dumps({k: router[k] for k in ("chosen", "steps")} | router["val"][router["chosen"]], indent=1))
    cfg = ClosedLoopConfig(
        policy=args.policy,
        episodes=args.episodes,
        seed=args.eval_seed,
        families=tuple(args.families.split(",")),
    )
    arms = {}
    for name in args.arms.split(","):
        report = evaluate_shield(
            out / name / "shield",
            cfg,
            out / name / "eval",
            workers=args.workers,
            base_cache=out / "base_pairs.jsonl",
            progress=lambda d, t, n=name: print(f"{n}: {d}/{t} ({time.time() - started:.0f} s)", flush=True),
        )
        rows = {r["perturbation"]: {k: r[k] for k in KEYS} for r in report["rows"] if r["task"] == "all"}
        perturbed = [r for f, r in rows.items() if f != "nominal"]
        arms[name] = {
            "families": rows,
            "mean_delta_perturbed": float(np.mean([r["delta_sr"] for r in perturbed])),
            "mean_fpr_perturbed": float(np.mean([r["fpr"] or 0.0 for r in perturbed])),
        }
        print(name, json.dumps({f: (r["delta_sr"], r["delta_ci95"]) for f, r in rows.items()}), flush=True)
    upstream = [f for f in UPSTREAM if f in cfg.families]
    result = {
        "data": RolloutDataset(args.data).provenance(),
        "seeds": {"first": args.eval_seed, "pairs_per_cell": args.episodes, "tasks": list(cfg.tasks)},
        "families": list(cfg.families),
        "router": router,
        "arms": arms,
        "targets": {
            "vision_upstream_delta_ge_0.05": {
                name: {f: a["families"][f]["delta_sr"] >= 0.05 for f in upstream} for name, a in arms.items()
            },
            "mean_delta_perturbed_ge_0.10_at_fpr_le_0.05": {
                name: a["mean_delta_perturbed"] >= 0.10 and a["mean_fpr_perturbed"] <= 0.05
                for name, a in arms.items()
            },
        },
        **wall_times(args.result, time.time() - started, fresh),
        "code": code_version(),
    }
    write_json(Path(args.result), result)


if __name__ == "__main__":
    main()
