"""Phase 2 commands: ``fit-subspace`` and ``potent``. Each reads a split rollout dataset and a Phase 1 run
folder, and writes into that folder: the corrector (``RUN/corrector/``), PNG figures and ``RUN/metrics.json``
(docs/correction.md)."""

from __future__ import annotations

import argparse

from vlashield.cli.common import out, with_progress


def add_parser(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser(
        "fit-subspace",
        help="PCA subspace and conceptors at the correction site (Figure 4)",
        description="Fit the PCA subspace U_k of the correction site (default: the injection site `probe` "
        "chose) and conceptors per behavioural class and failure type on the training episodes; save "
        "them as RUN/corrector/; Figure 4 (conceptor quota by layer and class) and the spectra.",
    )
    p.add_argument("data", help="split rollout dataset (vla-shield collect, then dataset split)")
    p.add_argument("--run", dest="run_dir", required=True, help="Phase 1 run folder (vla-shield phase1)")
    p.add_argument("--site", help="correction site (default: the run's injection site)")
    p.add_argument("--components", type=int, default=48, help="subspace dimension k (default 48)")
    p.add_argument("--aperture", type=float, help="conceptor aperture (default: Jaeger's rule on train)")
    p.set_defaults(run=run_fit_subspace)
    p = commands.add_parser(
        "potent",
        help="potent / null split of the correction site (which directions reach the action)",
        description="Run the frozen policy on held-out validation episodes from their seeds, take the "
        "Jacobian of the action chunk with respect to the corrector's site, and add the potent basis "
        "(99%% of mean J^T J) to RUN/corrector/; report how much of the site's variance lies in it.",
    )
    p.add_argument("data", help="split rollout dataset the corrector was fitted on")
    p.add_argument("--run", dest="run_dir", required=True, help="run folder holding RUN/corrector/")
    p.add_argument("--policy", default="pretrained", help="policy folder (default: the shipped TinyVLA)")
    p.add_argument("--per-task", type=int, default=2, help="held-out episodes per task (default 2)")
    p.set_defaults(run=run_potent)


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
    from vlashield.policies.tinyvla import load_policy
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
