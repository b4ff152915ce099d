"""Phase 2 commands: ``fit-subspace``, ``potent``, ``train-flow`` and ``rescue-test``. Each reads a
split rollout dataset and a Phase 1 run folder, and writes into that folder: the corrector
(``RUN/corrector/``), PNG figures and ``RUN/metrics.json`` (docs/correction.md). And ``recovery-data``:
what the scripted expert does from the states the policy fails from, for corrections learned from
recoveries (its own store)."""

from __future__ import annotations

import argparse

from vlashield.cli.common import out, progress_bar, with_progress
from vlashield.io import write_json


def add_parser(commands: argparse._SubParsersAction) -> None:
    def command(name: str, help: str, description: str, run, run_holds: str) -> argparse.ArgumentParser:
        p = commands.add_parser(name, help=help, description=description)
        p.add_argument("data", help="split rollout dataset (vla-shield collect, then dataset split)")
        p.add_argument("--run", dest="run_dir", required=True, help=f"run folder holding {run_holds}")
        p.set_defaults(run=run)
        return p

    def policy_option(p: argparse.ArgumentParser) -> None:
        p.add_argument("--policy", default="pretrained", help="policy folder (default: the shipped TinyVLA)")

    p = command(
        "fit-subspace",
        "PCA subspace and conceptors at the correction site (Figure 4)",
        "Fit the PCA subspace U_k of the correction site (default: the injection site `probe` chose) and "
        "conceptors per behavioural class and failure type on the training episodes; save them as "
        "RUN/corrector/; Figure 4 (conceptor quota by layer and class) and the spectra.",
        run_fit_subspace,
        "a Phase 1 run (vla-shield phase1)",
    )
    p.add_argument("--site", help="correction site (default: the run's injection site)")
    p.add_argument("--components", type=int, default=48, help="subspace dimension k (default 48)")
    p.add_argument("--aperture", type=float, help="conceptor aperture (default: Jaeger's rule on train)")
    p = command(
        "potent",
        "potent / null split of the correction site (which directions reach the action)",
        "Run the frozen policy on held-out validation episodes from their seeds, take the Jacobian of the "
        "action chunk with respect to the corrector's site, and add the potent basis (99%% of mean J^T J) "
        "to RUN/corrector/; report how much of the site's variance lies in it.",
        run_potent,
        "RUN/corrector/ (vla-shield fit-subspace)",
    )
    policy_option(p)
    p.add_argument("--per-task", type=int, default=2, help="held-out episodes per task (default 2)")
    p = command(
        "train-flow",
        "the flow-matching residual and its controls (Table 4)",
        "Train the conditional flow-matching residual f(z_t, c) on the corrector's training states "
        "(conceptor targets), and the Gaussian and own-encoder controls, early-stopped on val; saved as "
        "RUN/corrector/flow_<role>.",
        run_train_flow,
        "the risk head and RUN/corrector/",
    )
    p.add_argument(
        "--target",
        default="all",
        choices=("all", "conceptor", "gaussian", "own_encoder"),
        help="which role to train (default: the method and both controls)",
    )
    p.add_argument("--epochs", type=int, default=60, help="maximum epochs (early stopping on val loss)")
    p.add_argument("--max-norm", type=float, help="bound on |U_k f| (default: 95th pct of train targets)")
    p.add_argument("--potent-only", action="store_true", help="keep only the residual's potent part")
    p.add_argument("--seed", type=int, default=0)
    p = command(
        "rescue-test",
        "the correction's value with an oracle trigger: restored branches with and without it",
        "Restore held-out test episodes at the Phase 1 gate's first alarm and at t_f - H (failed episodes "
        "of the chosen families) or at a random step (successful ones), and continue with each role's "
        "correction for --budget steps and with the scripted expert; rescue and harm rates with Wilson "
        "intervals (resumable).",
        run_rescue,
        "the risk head, its gate, RUN/corrector/ and the flows",
    )
    policy_option(p)
    p.add_argument("--budget", type=int, default=20, help="steps the correction stays on (default 20)")
    p.add_argument("--families", default="action_noise,joint_noise", help="families of the failed episodes")
    p.add_argument("--max-failed", type=int, help="at most this many failed episodes")
    p.add_argument("--max-successful", type=int, help="at most this many successful episodes")
    p.add_argument("--out", help="also write the rescue summary to this JSON file")
    add_recovery_parser(commands)


def add_recovery_parser(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "recovery-data",
        help="the expert's next chunk from the states the policy fails from (resumable)",
        description="Replay the failed action- and joint-noise episodes (and random points of successful "
        "ones) of the chosen splits from their seeds and record, at each restore point, the policy's own "
        "chunk and site records, the scripted expert's next chunk and whether the expert succeeds from "
        "there; one store row per point in OUT (docs/correction.md).",
    )
    p.add_argument("data", help="split rollout dataset (vla-shield collect, then dataset split)")
    p.add_argument("--out", required=True, help="the recovery store to write (resumes)")
    p.add_argument("--policy", default="pretrained", help="policy folder (default: the shipped TinyVLA)")
    p.add_argument("--splits", default="train,val", help="splits to take points from (default train,val)")
    p.add_argument("--every", type=int, default=4, help="steps between failing points (default 4)")
    p.add_argument("--safe-points", type=int, default=2, help="random points per successful episode")
    p.add_argument("--families", default="action_noise,joint_noise", help="families of the failed episodes")
    p.set_defaults(run=run_recovery_data)


def run_recovery_data(args: argparse.Namespace) -> int:
    from vlashield.policies.factory import load_policy
    from vlashield.recovery.data import RecoveryConfig, collect_recovery
    from vlashield.rollout.dataset import RolloutDataset

    cfg = RecoveryConfig(
        every=args.every,
        safe_points=args.safe_points,
        families=tuple(f for f in args.families.split(",") if f),
        splits=tuple(args.splits.split(",")),
    )
    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    summary = with_progress(
        "restore points", lambda progress: collect_recovery(dataset, policy, args.out, cfg, progress)
    )
    for split, counts in summary.items():
        rates = ", ".join(f"{f} {r:.2f}" for f, r in counts["expert_success_from_failing"].items())
        out.print(
            f"{split}: {counts['failing']} failing points ({counts['episodes_failed']} episodes), "
            f"{counts['safe']} safe; the expert succeeds from the failing ones: {rates or '-'}"
        )
    out.print(f"wrote {args.out}")
    return 0


def run_fit_subspace(args: argparse.Namespace) -> int:
    from vlashield.correction.configuration_correction import CorrectionConfig
    from vlashield.correction.phase2 import run_fit_subspace as fit
    from vlashield.rollout.dataset import RolloutDataset

    cfg = CorrectionConfig(site=args.site, n_components=args.components, aperture=args.aperture)
    m = fit(RolloutDataset(args.data), args.run_dir, cfg)["subspace"]
    out.print(
        f"site {m['site']}: {m['n_components']} components explain {m['explained_variance']:.3f} of the "
        f"variance; aperture {m['aperture']:.3g} ({m['aperture_rule']})"
    )
    for name, q in m["quota"].items():
        out.print(f"  conceptor {name:28s} quota {q:.3f}  ({m['train_steps'][name]} training steps)")
    if m["skipped"]:
        out.print(f"  no conceptor (too few training steps): {', '.join(m['skipped'])}")
    out.print(f"wrote {args.run_dir}/corrector/ and {args.run_dir}/metrics.json")
    return 0


def run_potent(args: argparse.Namespace) -> int:
    from vlashield.correction.phase2 import run_potent as potent
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.dataset import RolloutDataset

    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    m = with_progress(
        "held-out episodes",
        lambda progress: potent(dataset, args.run_dir, policy, args.per_task, progress=progress),
    )["potent"]
    out.print(
        f"site {m['site']}: {m['rank']} of {m['width']} directions hold {m['energy']:.0%} of mean J^T J over "
        f"{m['states']} states; they carry {m['variance_fraction_site']:.3f} of the site's training variance "
        f"and {m['variance_fraction_subspace']:.3f} of U_k's"
    )
    out.print(f"wrote {args.run_dir}/corrector/ and {args.run_dir}/metrics.json")
    return 0


def flow_table(flows: dict[str, dict]) -> str:
    """Table 4 as text: one row per role."""
    keys = ("val_loss", "residual_norm", "mean_residual_norm", "direction_cosine", "nonzero_frac")
    lines = ["role          " + "  ".join(f"{k:>18s}" for k in keys)]
    for role, f in flows.items():
        lines.append(f"{role:13s} " + "  ".join(f"{f[k]:18.3f}" for k in keys))
    return "\n".join(lines)


def run_train_flow(args: argparse.Namespace) -> int:
    from vlashield.correction.phase2 import run_train_flow as train
    from vlashield.correction.training import ROLES, FlowConfig
    from vlashield.rollout.dataset import RolloutDataset

    cfg = FlowConfig(
        max_epochs=args.epochs, max_norm=args.max_norm, potent_only=args.potent_only, seed=args.seed
    )
    roles = ROLES if args.target == "all" else (args.target,)
    with progress_bar() as bar:
        jobs = {role: bar.add_task(f"flow: {role}", total=cfg.max_epochs) for role in roles}
        m = train(
            RolloutDataset(args.data),
            args.run_dir,
            cfg,
            roles,
            progress=lambda role, done, total: bar.update(jobs[role], completed=done, total=total),
        )
    out.print(flow_table({r: m["flows"][r] for r in roles}))
    out.print(f"wrote {args.run_dir}/corrector/flow_<role>.* and {args.run_dir}/metrics.json")
    return 0


def run_rescue(args: argparse.Namespace) -> int:
    from vlashield.correction.phase2 import rescue_table
    from vlashield.correction.rescue import RescueConfig
    from vlashield.correction.rescue import run_rescue as rescue
    from vlashield.policies.factory import load_policy
    from vlashield.rollout.dataset import RolloutDataset

    cfg = RescueConfig(
        budget=args.budget,
        families=tuple(f for f in args.families.split(",") if f),
        max_failed=args.max_failed,
        max_successful=args.max_successful,
    )
    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    m = with_progress("restore points", lambda progress: rescue(dataset, args.run_dir, policy, cfg, progress))
    out.print(rescue_table(m["rescue"]))
    if args.out:
        write_json(args.out, m["rescue"] | dataset.provenance())
    out.print(f"wrote {args.run_dir}/rescue_rows.json and {args.run_dir}/metrics.json")
    return 0
