"""The learned value gate: fit on counterfactual branches, judged offline on held-out branches and closed
loop on held-out seeds against the hysteresis gate on the same pairs.

    python benchmarks/value_gate.py --branches DIR [DIR ...] --shield BASE --out OUT [--episodes 20]
        [--eval-seed 6100000] [--base-cache FILE] [--compare NAME=PAIRS_DIR ...] [--workers 2]

Each DIR holds ``train/``, ``val/`` and ``test/``: ``vla-shield branch`` of one collection's three splits
(split by layout, so no layout is in two), all made with the shield folder BASE; several DIRs are pooled
split by split (e.g. a uniform run and a ``--points near_failure`` run) and step 2 is reported for the
pool and for each DIR alone.

1. **Fit** (``fit_from_branches``): value models on train branches; regularisation and the threshold for
   a per-state false-trigger budget of 0.05 on val branches; the shield BASE gated by it ->
   ``OUT/value/shield``.
2. **Offline, test branches** (looked at once): the mean realised value per state (engaged actuator's
   success - bare success, 0 where nothing engages) with Newcombe's interval, rescues, harms, false
   triggers, for the value gate, for BASE's own rule at those states (its actuator where p >= its entry
   threshold), for every actuator always engaged, and for the oracle (the best actuator where it helps).
3. **Closed loop** (``evaluate_shield``, seeds ``--eval-seed``+, ``--episodes`` pairs per task and family,
   base arms shared through ``--base-cache``): the value-gated shield against the base policy, and against
   each ``--compare`` arm's pairs (e.g. the hysteresis gate chosen by tune-shield) on the same pairs.
4. ``benchmarks/results/value_gate.json`` and ``value_gate.png`` (realised value per actuator by risk).

Targets: mean Delta SR > 0 on every family where the test branches show a positive value of an
actuator the gate may engage (the handover is a ceiling, not one of them),
per-step FPR <= 0.05, nominal SR within 0.02 of base, and above the best hysteresis gate's mean Delta SR
on the same pairs; over all perturbed families mean Delta SR >= +0.10 at FPR <= 0.05.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

from vlashield import seeds
from vlashield.envs.perturbations import FAMILIES
from vlashield.evaluation.branches import branch_manifest, branch_sets, read_branches
from vlashield.evaluation.closed_loop import ClosedLoopConfig, evaluate_shield
from vlashield.io import code_version, read_jsonl, write_json
from vlashield.policies.factory import load_policy
from vlashield.shield import ValueGateConfig, load_shield
from vlashield.shield.artifact import fit_value_shield
from vlashield.shield.value_gate import branch_table, engagement_value, realised
from vlashield.stats import PairedOutcomes

PERTURBED = [f for f in FAMILIES if f != "nominal"]


def rules(gate, base, table) -> dict:
    """Every rule's realised value on ``table``'s states (module doc, step 2)."""
    p = np.asarray(table["features"])[:, table["names"].index("p")]
    entry, own = base.config.gate.entry_threshold(None), base.config.actuators.actuators[0]
    out = {"value_gate": realised(gate, table)}
    if own in table["value"]:
        out[f"base_rule ({own} at p >= {entry:.3f})"] = engagement_value(
            [own if q >= entry else None for q in p], table
        )
    out |= {f"always_{a}": engagement_value([a] * len(p), table) for a in table["value"]}
    best = [max(table["value"], key=lambda a: table["value"][a][i]) for i in range(len(p))]
    out["oracle"] = engagement_value(
        [a if table["value"][a][i] > 0 else None for i, a in enumerate(best)], table
    )
    return out


def family_of(episode: str) -> str:
    return episode.split("|")[1].split("/")[0]


def subset(table: dict, keep: np.ndarray) -> dict:
    """The states of ``table`` where ``keep`` (S,) holds."""
    out = {"names": table["names"], "value": {a: v[keep] for a, v in table["value"].items()}}
    for key in ("features", "y", "bare_success"):
        out[key] = np.asarray(table[key])[keep]
    for key in ("tasks", "episodes"):
        out[key] = [x for x, k in zip(table[key], keep) if k]
    return out


def offline(gate, base, table) -> dict:
    families = np.array([family_of(e) for e in table["episodes"]])
    return {
        "all": rules(gate, base, table),
        "families": {
            f: rules(gate, base, subset(table, families == f)) for f in FAMILIES if (families == f).any()
        },
    }


def versus(pairs: list[dict], other: list[dict]) -> dict:
    """The value-gated shield against another shield on the pairs both ran: successes and exact McNemar."""
    theirs = {(p["task"], p["family"], p["seed"]): p["shield_success"] for p in other}
    common = [
        (p["shield_success"], theirs[k])
        for p in pairs
        if (k := (p["task"], p["family"], p["seed"])) in theirs
    ]
    c = PairedOutcomes.of((other, value) for value, other in common)  # the value gate as the treated arm
    return {
        "pairs": c.n,
        "value_sr": c.treated_sr if c.n else None,
        "other_sr": c.base_sr if c.n else None,
        "wins": c.rescues,
        "losses": c.harms,
        "p_value": c.p_value(),
    }


def plot(table, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.asarray(table["features"])[:, table["names"].index("p")]
    edges = np.quantile(p, np.linspace(0, 1, 6))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for a, v in table["value"].items():
        centres, means = [], []
        for lo, hi in itertools.pairwise(edges):
            keep = (p >= lo) & (p <= hi)
            if keep.any():
                centres.append(p[keep].mean())
                means.append(v[keep].mean())
        ax.plot(centres, means, marker="o", label=a)
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("calibrated risk p at the state (quintile bins)")
    ax.set_ylabel("value: success(arm) - success(bare)")
    ax.set_title("Counterfactual value of intervening, test branches")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--branches", required=True, nargs="+", help="folders with train/, val/, test/ branches (pooled)"
    )
    parser.add_argument("--shield", required=True, help="the shield folder the branches were made with")
    parser.add_argument("--out", required=True, help="work folder (the value-gated shield, pairs)")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--actuators", default=",".join(ValueGateConfig.actuators))
    parser.add_argument(
        "--episodes", type=int, default=20, help="pairs per task and family (0: offline only)"
    )
    parser.add_argument("--eval-seed", type=int, default=seeds.EVALUATE.first)
    parser.add_argument("--base-cache", help="JSON-lines base arms shared with other evaluations")
    parser.add_argument("--compare", nargs="*", default=[], help="NAME=DIR: another arm's evaluate folder")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--result", default="benchmarks/results/value_gate.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    started, out, roots = time.time(), Path(args.out), [Path(b) for b in args.branches]
    policy = load_policy(args.policy)
    base = load_shield(args.shield, policy)
    config = ValueGateConfig(actuators=tuple(args.actuators.split(",")))
    splits = {s: [r / s for r in roots] for s in ("train", "val")}
    (fit_rows, val_rows), budget = branch_sets([splits["train"], splits["val"]], args.shield)
    gate, fit = fit_value_shield(
        fit_rows, val_rows, budget, args.shield, out / "value" / "shield", policy, config
    )
    arms = tuple(branch_manifest(roots[0] / "test")["config"]["actuators"])
    test = branch_table([row for r in roots for row in read_branches(r / "test")], arms)
    result = {
        "branches": [{s: branch_manifest(r / s)["config"] for s in ("train", "val", "test")} for r in roots],
        "fit": fit | {"min_p": gate.config.min_p},
        "offline_test": offline(gate, base, test),
    }
    if len(roots) > 1:
        result["offline_test_per_folder"] = [
            offline(gate, base, branch_table(read_branches(r / "test"), arms)) for r in roots
        ]
    plot(test, Path(args.result).with_suffix(".png"))
    print(json.dumps(result["offline_test"]["all"], indent=1), flush=True)
    if args.episodes == 0:  # offline only
        result["code"] = code
        write_json(args.result, result)
        return

    cfg = ClosedLoopConfig(policy=args.policy, episodes=args.episodes, seed=args.eval_seed)
    folder = out / f"eval_{args.eval_seed}" / "value"
    report = evaluate_shield(
        out / "value" / "shield",
        cfg,
        folder,
        workers=args.workers,
        base_cache=args.base_cache,
        progress=lambda d, t: print(f"evaluate value: {d}/{t} ({time.time() - started:.0f} s)", flush=True),
    )
    rows = {r["perturbation"]: r for r in report["rows"] if r["task"] == "all"}
    pairs = read_jsonl(folder / "pairs.jsonl")
    compare = {}
    for spec in args.compare:
        name, path = spec.split("=", 1)
        other = read_jsonl(Path(path) / "pairs.jsonl")
        compare[name] = {
            "all": versus(pairs, other),
            **{f: versus([p for p in pairs if p["family"] == f], other) for f in FAMILIES},
        }
    positive = [  # families where an actuator the gate may engage has a positive value on the test branches
        f
        for f, v in result["offline_test"]["families"].items()
        if max(v[f"always_{a}"]["mean_value"] for a in gate.config.actuators) > 0
    ]
    perturbed = [rows[f] for f in PERTURBED if f in rows]
    mean_delta = float(np.mean([r["delta_sr"] for r in perturbed]))
    mean_fpr = float(np.mean([r["fpr"] or 0.0 for r in perturbed]))
    result |= {
        "closed_loop": {
            "seeds": {"first": args.eval_seed, "pairs_per_task_and_family": args.episodes},
            "rows": rows,
        },
        "versus": compare,
        "targets": {
            "families_with_positive_test_value": positive,
            "delta_sr_positive_there": {f: rows[f]["delta_sr"] > 0 for f in positive if f in rows},
            "fpr_at_most_0.05": {f: r["fpr"] is not None and r["fpr"] <= 0.05 for f, r in rows.items()},
            "nominal_within_0.02": rows["nominal"]["delta_sr"] >= -0.02 if "nominal" in rows else None,
            "mean_delta_sr_perturbed": mean_delta,
            "mean_fpr_perturbed": mean_fpr,
            "met_mean_0.10_at_fpr_0.05": mean_delta >= 0.10 and mean_fpr <= 0.05,
        },
        "seconds_this_call": round(time.time() - started),
    }
    print(json.dumps(result["targets"], indent=1))
    result["code"] = code
    write_json(args.result, result)


if __name__ == "__main__":
    main()
