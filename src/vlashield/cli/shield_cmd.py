"""Phase 3 commands: ``make-shield`` (a shield folder from a run and a config), ``tune-shield`` (candidates
closed loop on tuning seeds, the chosen one saved), ``evaluate`` (the paired closed-loop evaluation on
held-out seeds), ``branch`` (counterfactual branches: the value of each actuator at sampled states) and
``fit-value-gate`` (a shield whose gate is learned from branches), ``route-shield`` (a shield whose
residual a failure-domain router sends to an expert or a vision-encoder site) and ``view-shield`` (a
shield that turns back a camera found turned at the episode's first step).
docs/shield.md describes the folder, the gate, the actuators, the evaluation and the branches."""

from __future__ import annotations

import argparse
from pathlib import Path

from vlashield.cli.common import add_pool_options, add_task_options, console, out, with_progress
from vlashield.io import write_json


def _family_list(value: str) -> tuple[str, ...]:
    return tuple(f.strip() for f in value.split(",") if f.strip())


def _closed_loop_options(p: argparse.ArgumentParser, seed: int, episodes: int) -> None:
    p.add_argument("--policy", default="pretrained", help="policy spec (default: the shipped TinyVLA)")
    p.add_argument("--episodes", type=int, default=episodes, help=f"pairs per task and family ({episodes})")
    p.add_argument("--seed", type=int, default=seed, help=f"first seed (default {seed:,})")
    add_task_options(p, "default: the five-task suite")
    p.add_argument(
        "--families",
        type=_family_list,
        help="comma-separated families or variants (image_blur/intermittent50; default: the five families)",
    )
    add_pool_options(p)
    p.add_argument("--out", required=True, help="output folder")


def add_parser(commands: argparse._SubParsersAction) -> None:
    from vlashield import seeds
    from vlashield.evaluation.branches import BranchConfig
    from vlashield.evaluation.tuning import CANDIDATES
    from vlashield.rectification.view import ViewConfig
    from vlashield.shield.value_gate import ValueGateConfig

    make = commands.add_parser(
        "make-shield",
        help="a shield folder from a Phase 1/2 run and a ShieldConfig file",
        description="Build a shield (risk head, gate, actuators, corrector) for the policy the run was made "
        "with, from a JSON/YAML ShieldConfig, and save it as a folder.",
    )
    make.add_argument("--run", dest="run_dir", required=True, help="Phase 1/2 run folder")
    make.add_argument("--config", required=True, help="ShieldConfig as .json or .yaml")
    make.add_argument("--policy", default="pretrained", help="policy spec (default: the shipped TinyVLA)")
    make.add_argument("--out", required=True, help="shield folder to write")
    make.set_defaults(run=run_make)

    tune = commands.add_parser(
        "tune-shield",
        help="choose gate and actuators closed loop on tuning seeds",
        description="Evaluate candidate shields (the paper-faithful one, and residual, replan, resample, "
        "retry, handover at each gate level chosen on val, named REMEDY@LEVEL) paired against the base "
        f"policy on tuning seeds ({seeds.TUNE.first:,}+), and save the one the rule picks as OUT/shield "
        "(rule and figures in OUT/tuning.json).",
    )
    tune.add_argument("data", help="the split rollout dataset of the run")
    tune.add_argument("--run", dest="run_dir", required=True, help="Phase 1/2 run folder")
    tune.add_argument(
        "--candidates", type=_family_list, default=CANDIDATES, help="comma-separated names (default: all)"
    )
    tune.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a shield folder made elsewhere (e.g. fit-value-gate's) as one more candidate; repeatable",
    )
    _closed_loop_options(tune, seeds.TUNE.first, 4)
    tune.set_defaults(run=run_tune)

    ev = commands.add_parser(
        "evaluate",
        help="paired closed-loop evaluation: shield vs the same policy unshielded (resumable)",
        description="For every task, family and seed, run the base policy and the shield from the same "
        "seed and perturbation realisation; OUT/closed_loop.json and .md with Wilson intervals, the "
        "paired Delta SR interval, exact McNemar p and per-step FPR/TPR. "
        f"Held-out seeds: {seeds.EVALUATE.first:,}+.",
    )
    ev.add_argument("--shield", required=True, help="shield folder (make-shield or tune-shield)")
    _closed_loop_options(ev, seeds.EVALUATE.first, 20)
    ev.set_defaults(run=run_evaluate)

    br = commands.add_parser(
        "branch",
        help="counterfactual branches: the value of each actuator at sampled states (resumable)",
        description="At sampled steps of a split's episodes, restore the simulator, perturbation, policy "
        "and shield state and continue once bare and once with each actuator engaged; OUT/shards (a "
        "branch per row, with the gate's inputs at the state) and OUT/branch_summary.{json,md}: the value "
        "of intervening (arm - bare success) per actuator and family, with paired intervals.",
    )
    br.add_argument("data", help="a split rollout dataset (its episodes are replayed from their seeds)")
    br.add_argument("--shield", required=True, help="shield folder: risk head, corrector, actuator settings")
    br.add_argument("--split", default="val", choices=("train", "val", "test"), help="episodes to branch")
    br.add_argument(
        "--actuators",
        type=_family_list,
        default=BranchConfig.actuators,
        help=f"arms besides bare (default: {','.join(BranchConfig.actuators)})",
    )
    br.add_argument("--states", type=int, default=BranchConfig.states, help="restore points per episode")
    br.add_argument("--budget", type=int, default=BranchConfig.budget, help="steps a remedy stays engaged")
    br.add_argument("--families", type=_family_list, help="comma-separated families (default: all five)")
    br.add_argument("--max-episodes", type=int, help="episodes to branch (default: every one of the split)")
    br.add_argument("--seed", type=int, default=0, help="seeds the choice of points")
    br.add_argument(
        "--points",
        choices=("uniform", "near_failure"),
        default="uniform",
        help="uniform over each episode, or the window before t_f of failed ones (see --window)",
    )
    br.add_argument("--window", type=int, default=BranchConfig.window, help="near_failure: steps before t_f")
    add_pool_options(br)
    br.add_argument("--out", required=True, help="output folder")
    br.set_defaults(run=run_branch)

    vg = commands.add_parser(
        "fit-value-gate",
        help="a shield whose learned gate engages the actuator with the highest predicted value",
        description="Fit per-actuator value models on the branches of one split (--branches), choose their "
        "regularisation and the threshold for a false-trigger budget on another split's branches (--val), "
        "and save the shield folder the branches were made with, gated by it, to OUT "
        "(OUT/value_gate_fit.json: the validation figures).",
    )
    vg.add_argument(
        "--branches",
        required=True,
        action="append",
        help="`vla-shield branch` output of the fitting split (repeat to pool, e.g. uniform + near-failure)",
    )
    vg.add_argument(
        "--val", required=True, action="append", help="`vla-shield branch` output of the validation split"
    )
    vg.add_argument("--shield", required=True, help="the shield folder both were branched with")
    vg.add_argument(
        "--actuators",
        type=_family_list,
        default=ValueGateConfig.actuators,
        help=f"what it may engage (default: {','.join(ValueGateConfig.actuators)})",
    )
    vg.add_argument(
        "--fpr-budget", type=float, default=ValueGateConfig.fpr_budget, help="per-state false triggers"
    )
    vg.add_argument("--policy", default="pretrained", help="policy spec (default: the shipped TinyVLA)")
    vg.add_argument("--out", required=True, help="shield folder to write")
    vg.set_defaults(run=run_fit_value_gate)

    rs = commands.add_parser(
        "route-shield",
        help="a shield whose residual goes to the site of the failure domain a router reads",
        description="Fit a failure-domain router (action-expert vs vision-upstream; logistic, its C and "
        "site set chosen on val) on a collection with expert and vision sites, and save a copy of the "
        "shield folder --shield whose residual entries write the routed domain's correction: the "
        "shield's own for the action-expert domain, --vision-run's (a Phase 2 run at the vision route) "
        "for the upstream one (OUT/router_fit.json: the validation figures).",
    )
    rs.add_argument("data", help="split collection with the router's sites (the `vision` preset)")
    rs.add_argument("--shield", required=True, help="shield folder with a residual (its correction: expert)")
    rs.add_argument("--vision-run", required=True, help="Phase 2 run whose corrector sits at --vision-site")
    rs.add_argument("--expert-site", default="expert.layer.8", help="the shield's correction site")
    rs.add_argument("--vision-site", default="vision.out", help="the upstream correction's site")
    rs.add_argument("--policy", default="pretrained", help="policy spec (default: the shipped TinyVLA)")
    rs.add_argument("--out", required=True, help="shield folder to write")
    rs.set_defaults(run=run_route_shield)

    vw = commands.add_parser(
        "view-shield",
        help="a shield that restores a camera's light, noise, blur or turn found at the episode's first step",
        description="Fit view rectification (per task and camera the median of nominal first images, "
        "masked to what layouts do not change) and save a copy of the shield folder --shield that compares "
        "each episode's first images with it: a camera of --blur-cameras whose light, noise or blur (more "
        "than --min-sigma px) a model explains is restored, one of --cameras turned by more than "
        "--min-degrees is warped back, in every image of the episode, each correction only where it brings "
        "the image closer to the nominal view by --min-gain (docs/rectification.md).",
    )
    vw.add_argument("--shield", required=True, help="shield folder to add view rectification to")
    vw.add_argument(
        "--cameras",
        type=_family_list,
        help="cameras to turn back (default: the policy's cameras that ride a moving body, e.g. a wrist's)",
    )
    vw.add_argument(
        "--blur-cameras",
        type=_family_list,
        help="cameras whose light, noise and blur are restored (default: every camera the policy sees)",
    )
    add_task_options(vw, "default: the five-task suite")
    vw.add_argument("--episodes", type=int, default=ViewConfig.fit_episodes, help="nominal first images")
    vw.add_argument("--seed", type=int, default=ViewConfig.fit_seed, help="their first seed")
    vw.add_argument("--min-degrees", type=float, default=ViewConfig.min_degrees, help="smaller turns stay")
    vw.add_argument("--min-sigma", type=float, default=ViewConfig.min_sigma, help="smaller blurs stay (px)")
    vw.add_argument(
        "--onset-ratio",
        type=float,
        default=ViewConfig.onset_ratio,
        help="also look for a blur that begins later, where a chunk's image keeps less than this share of "
        "the last sharp one's detail (0.05 measured; default 0: off)",
    )
    vw.add_argument(
        "--knock-ratio",
        type=float,
        default=ViewConfig.knock_ratio,
        help="also re-align a fixed camera whose chunk image lies this many times further from its reference "
        "than its first one (default 0: off)",
    )
    vw.add_argument(
        "--min-gain",
        type=float,
        default=ViewConfig.min_gain,
        help="a correction is kept where it removes this share of the mismatch to the nominal view",
    )
    vw.add_argument("--policy", default="pretrained", help="policy spec (default: the shipped TinyVLA)")
    vw.add_argument("--out", required=True, help="shield folder to write")
    vw.set_defaults(run=run_view_shield)


def _config(args: argparse.Namespace):
    from vlashield.envs.perturbations import FAMILIES
    from vlashield.envs.tasks import DEFAULT_TASKS
    from vlashield.evaluation.closed_loop import ClosedLoopConfig

    return ClosedLoopConfig(
        policy=args.policy,
        tasks=args.tasks or DEFAULT_TASKS,
        families=args.families or tuple(FAMILIES),
        episodes=args.episodes,
        seed=args.seed,
    )


def run_make(args: argparse.Namespace) -> int:
    from vlashield.config import load_config
    from vlashield.policies.factory import load_policy
    from vlashield.shield import ShieldConfig, build_shield, save_shield

    config = load_config(ShieldConfig, args.config)
    save_shield(build_shield(args.run_dir, load_policy(args.policy), config), args.out, args.run_dir)
    out.print(f"wrote the shield to {args.out}")
    return 0


def _named_folders(specs: list[str]) -> dict[str, str]:
    """``["value=runs/v/shield"]`` -> ``{"value": "runs/v/shield"}``."""
    named = {}
    for spec in specs:
        name, sep, folder = spec.partition("=")
        if not sep or not name or not folder:
            raise ValueError(f"--extra takes NAME=DIR, got {spec!r}")
        named[name] = folder
    return named


def run_tune(args: argparse.Namespace) -> int:
    from vlashield.evaluation.tuning import tune_shield
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.dataset import RolloutDataset

    def work(progress):
        return tune_shield(
            args.run_dir,
            RolloutDataset(args.data),
            load_policy(args.policy),
            _config(args),
            args.out,
            names=tuple(args.candidates),
            extra=_named_folders(args.extra),
            workers=args.workers,
            ray_address=args.ray_address,
            progress=lambda name, done, total: progress(done, total),
        )

    result = with_progress("tuning pairs (per candidate)", work)
    out.print((Path(args.out) / "tuning.md").read_text())
    out.print(f"chosen: {result['chosen']} -> {Path(args.out) / 'shield'}")
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    from vlashield.evaluation.closed_loop import evaluate_shield

    console.print(f"paired evaluation of {args.shield} -> {args.out}")
    with_progress(
        "pairs",
        lambda progress: evaluate_shield(
            args.shield,
            _config(args),
            args.out,
            workers=args.workers,
            ray_address=args.ray_address,
            progress=progress,
        ),
    )
    out.print((Path(args.out) / "closed_loop.md").read_text())
    return 0


def run_branch(args: argparse.Namespace) -> int:
    from vlashield.envs.perturbations import FAMILIES
    from vlashield.evaluation.branches import BranchConfig, run_branches

    cfg = BranchConfig(
        split=args.split,
        actuators=tuple(args.actuators),
        states=args.states,
        budget=args.budget,
        families=args.families or tuple(FAMILIES),
        max_episodes=args.max_episodes,
        seed=args.seed,
        points=args.points,
        window=args.window,
    )
    console.print(f"branching {args.data} ({args.split}) with {args.shield} -> {args.out}")
    with_progress(
        "restore points",
        lambda progress: run_branches(
            args.data,
            args.shield,
            cfg,
            args.out,
            workers=args.workers,
            ray_address=args.ray_address,
            progress=progress,
        ),
    )
    out.print((Path(args.out) / "branch_summary.md").read_text())
    return 0


def run_fit_value_gate(args: argparse.Namespace) -> int:
    from vlashield.evaluation.branches import branch_sets
    from vlashield.policies.factory import load_policy
    from vlashield.shield import ValueGateConfig
    from vlashield.shield.artifact import fit_value_shield

    config = ValueGateConfig(actuators=tuple(args.actuators), fpr_budget=args.fpr_budget)
    (fit, val), budget = branch_sets([args.branches, args.val], args.shield)
    gate, figures = fit_value_shield(
        fit, val, budget, args.shield, args.out, load_policy(args.policy), config
    )
    v = figures["val"]
    out.print(
        f"value gate: threshold {gate.threshold:.3f}, min p {gate.config.min_p:.3f}; on val "
        f"{v['triggers']} triggers ({v['false_triggers']} of {v['negatives']} y=0 states), mean value per "
        f"state {v['mean_value']:+.3f} ({v['rescues']} rescues, {v['harms']} harms) -> {args.out}"
    )
    return 0


def run_route_shield(args: argparse.Namespace) -> int:

    from vlashield.policies.factory import load_policy
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.shield import RouterConfig, route_shield
    from vlashield.shield.routing import fit_router

    routes = {"action_expert": args.expert_site, "vision_upstream": args.vision_site}
    router, figures = fit_router(RolloutDataset(args.data), RouterConfig(routes=routes))
    route_shield(args.shield, router, args.vision_run, args.out, load_policy(args.policy))
    write_json(Path(args.out) / "router_fit.json", figures)
    chosen = figures["val"][figures["chosen"]]
    out.print(
        f"router on {figures['chosen']} sites ({len(chosen['sites'])}): val accuracy "
        f"{chosen['accuracy']:.3f}, AUC {chosen['auc'] if chosen['auc'] is None else round(chosen['auc'], 3)}"
        f" over {chosen['steps']} steps -> {args.out}"
    )
    return 0


def run_view_shield(args: argparse.Namespace) -> int:
    from vlashield.envs.tasks import DEFAULT_TASKS
    from vlashield.policies.factory import load_policy
    from vlashield.rectification.view import ViewConfig, fit_summary, fit_view
    from vlashield.shield import with_view

    policy = load_policy(args.policy)
    cfg = ViewConfig(
        cameras=args.cameras,
        blur_cameras=args.blur_cameras,
        fit_seed=args.seed,
        fit_episodes=args.episodes,
        min_degrees=args.min_degrees,
        min_sigma=args.min_sigma,
        onset_ratio=args.onset_ratio,
        knock_ratio=args.knock_ratio,
        min_gain=args.min_gain,
    )
    view = fit_view(policy, args.tasks or DEFAULT_TASKS, cfg)
    with_view(args.shield, view, args.out, policy)
    kept = {t: {c: round(v, 2) for c, v in cams.items()} for t, cams in fit_summary(view).items()}
    turns, blurs = list(view.config.cameras or ()), list(view.config.blur_cameras or ())
    out.print(
        f"view rectification: turns of {turns}, blurs of {blurs} "
        f"(reference pixels kept: {kept}) -> {args.out}"
    )
    return 0
