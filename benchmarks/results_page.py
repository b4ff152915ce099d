"""The tables of README.md and docs/, rendered from the stored results (never copied by hand).

    python benchmarks/results_page.py            # rewrite every table in README.md and docs/*.md
    python benchmarks/results_page.py --check    # exit 1 where a file differs from what the JSON renders

Each table sits between ``<!-- results:NAME [FILE] -->`` and ``<!-- /results:NAME -->`` (FILE: the results
JSON in ``benchmarks/results/`` it is rendered from, for the tables that take one); README.md must hold
the ``closed_loop`` and ``risk_head`` tables.

- ``closed_loop``: the quick demo's shield (``paper+view``: the paper-faithful shield with view
  rectification) against the policy alone, per perturbation family, **pooled over every seed block it
  was evaluated on** (the blocks are samples, not candidates; :data:`BLOCKS`), with the per-block Delta SR
  beside the pooled one. Pooling adds the paired counts (both succeed, shield only = rescues, base only =
  harms, neither); the interval is Newcombe's paired score interval and p the exact McNemar test
  (``vlashield.stats``), as for a single block.
- ``recovery_rescue FILE``: the oracle-trigger rescue test of corrections learned from recoveries
  (``benchmarks/recovery_correction.py``): per arm, rescue of failing and harm at safe test points with
  Wilson intervals, and each correction's exact McNemar p against the random control, by episode (its
  points are not independent) and by point, from the rows file.
- ``view_rectification FILE``: a shield with view rectification against the policy alone per family
  (``benchmarks/view_rectification.py``), with the pooled perturbed families where the file has them and
  the same shield without the rectifier beside.
- ``policy_eval``: the shipped policy's success per task and family with Wilson intervals
  (``vla-shield policy eval``: ``policy_eval_nominal50.json`` and ``policy_eval_families10.json``).
- ``env_check FILE``: the scripted expert's success per task and family (``vla-shield env check``).
- ``closed_loop_arms FILE``: the eval-run shield chosen by tune-shield beside the paper-faithful, handover
  and always-on arms per family (``benchmarks/closed_loop.py``).
- ``view_probes``: every setting of the view rectifier chosen or checked on probe seeds, its candidates,
  what each did, the choice and the shipped value (``benchmarks/view_probes.py``); ``view_probe FILE``: one
  closed-loop probe's arms per task, paired against the policy alone.
- ``risk_seeds FILE``: Phase 1's figures per risk-head training seed with their targets
  (``benchmarks/risk_quality.py``); ``risk_runs FILE``: the paper's Table 3 runs A-D.
- ``risk_head``: the risk head's time-matched AUC on pre-failure steps against the baselines given the
  same inputs and tuning, on both test sets, over the three training seeds (``risk_quality*.json``).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from vlashield.correction.rescues import arm_mcnemar
from vlashield.envs.perturbations import FAMILIES as PERTURBATION_FAMILIES
from vlashield.stats import PairedOutcomes

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"

# (results file, seed block, how its per-family "all tasks" rows are read): every block on which the
# quick demo's paper+view shield (shield id 1e07d5718c58c62c where the file records it) was evaluated.
# Pooled from each row's totals (n, base SR, rescues, harms fix the paired 2x2 table exactly); the
# blocks' pair files were not committed, so single pairs cannot be audited.
BLOCKS = (
    ("view_rectification_blur.json", 6_400_000, lambda d: d["arms"]["view"]),
    (  # image_blur only, after the blur's sigma was fitted over the mask's interior
        "view_rectification_blur_interior.json",
        6_500_000,
        lambda d: {r["perturbation"]: r for r in d["rows"] if r["task"] == "all"},
    ),
    (
        "view_rectification_onset_families.json",
        6_800_000,
        lambda d: {r["perturbation"]: r for r in d["rows_without_onset"] if r["task"] == "all"},
    ),
)
FAMILIES = tuple(PERTURBATION_FAMILIES)  # nominal and the paper's four, in Table 1's order
REMEDY = {
    "image_blur": "view rectifier: deblurring",
    "camera_shift": "view rectifier: the wrist camera turned back",
}


def counts(row: dict) -> PairedOutcomes:
    """A closed-loop row's paired counts."""
    n, rescues, harms = int(row["n"]), int(row["rescues"]), int(row["harms"])
    both = round(row["base_sr"] * n) - harms
    return PairedOutcomes(both, rescues, harms, n - both - rescues - harms)


def pooled(rows: list[dict]) -> dict:
    """The pooled figures of several blocks' rows of one family."""
    c = sum((counts(r) for r in rows), PairedOutcomes())
    return {"n": c.n, "base_sr": c.base_sr, "shield_sr": c.treated_sr, "delta": c.delta,
            "ci": tuple(c.delta_ci95()), "rescues": c.rescues, "harms": c.harms, "p": c.p_value(),
            "rectified": sum(int(r.get("rectified") or 0) for r in rows)}  # fmt: skip


def _signed(x: float, digits: int = 2) -> str:
    return f"{x:+.{digits}f}".replace("-", "−")


def _delta(delta: float, interval) -> str:
    """A Delta SR with its 95% interval: ``+0.22 [+0.15, +0.29]``."""
    return f"{_signed(delta)} [{_signed(interval[0])}, {_signed(interval[1])}]"


def closed_loop_table() -> str:
    blocks = [(name, seed, read(json.loads((RESULTS / name).read_text()))) for name, seed, read in BLOCKS]
    lines = [
        "| family | pairs | blocks pooled | base SR | shield SR | Delta SR [95%] | rescues / harms | p | "
        "per block | remedy responsible |",
        "|---|---:|---|---:|---:|---|---|---:|---|---|",
    ]
    for family in FAMILIES:
        found = [(seed, rows[family]) for _, seed, rows in blocks if family in rows]
        p = pooled([row for _, row in found])
        per_block = ", ".join(f"{_signed(row['delta_sr'])} ({seed / 1e6:g}M)" for seed, row in found)
        significant = p["ci"][0] > 0 or p["ci"][1] < 0
        remedy = REMEDY.get(family, "-") if significant and p["rectified"] else "- (no change)"
        lines.append(
            f"| {family} | {p['n']} | {len(found)} | {p['base_sr']:.2f} | {p['shield_sr']:.2f} | "
            f"{_delta(p['delta'], p['ci'])} | {p['rescues']} / "
            f"{p['harms']} | {p['p']:.1g} | {per_block} | {remedy} |"
        )
    sources = ", ".join(f"`benchmarks/results/{name}`" for name, _, _ in BLOCKS)
    return "\n".join([*lines, "", f"Rendered by `python benchmarks/results_page.py` from {sources}."])


def risk_head_table() -> str:
    lines = [
        "| test set | failures | risk head | SAFE-style MLP | SAFE-style LSTM | linear probe | "
        "(task, variant, step) | clock |",
        "|---|---:|---|---|---|---|---|---|",
    ]
    for name, label in (("risk_quality.json", "first"), ("risk_quality_fresh.json", "fresh")):
        d = json.loads((RESULTS / name).read_text())
        seeds = d["seeds"]

        def spread(get, seeds: list = seeds) -> str:
            values = [get(s) for s in seeds]
            return f"{np.mean(values):.3f} ({min(values):.3f}-{max(values):.3f})"

        cells = [spread(lambda s: s["auc_time_matched"]["value"])]
        cells += [spread(lambda s, b=b: s["baselines"][b]["value"])
                  for b in ("safe_mlp", "safe_lstm", "linear_probe", "context", "clock")]  # fmt: skip
        lines.append(
            f"| {label} ({d['split']['test']} episodes) | {d['test_failures']} | " + " | ".join(cells) + " |"
        )
    return "\n".join([
        *lines, "",
        "Time-matched AUC on the test split (AUC within episode-step bins, so the clock cannot score: "
        "`vlashield.risk.metrics.time_matched`), mean over the three risk-head training seeds (range); "
        "baselines tuned on the same validation split. Rendered by `python benchmarks/results_page.py` from "
        "`benchmarks/results/risk_quality.json` and `risk_quality_fresh.json`.",
    ])  # fmt: skip


def _rate(entry: dict) -> str:
    low, high = entry["ci95"]
    return f"{entry['rate']:.2f} [{low:.2f}, {high:.2f}] ({entry['hits']}/{entry['n']})"


def recovery_rescue_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    rescue, chosen = d["rescue"], d["chosen"]

    def label(arm: str) -> str:
        base = "residual" if arm.startswith("residual") else arm
        if arm == "random":
            return "random direction, the residual's norm"
        if arm == "expert":
            return "scripted expert (ceiling)"
        cfg = chosen[base]
        rounds = d.get("rounds") or []
        which = f", DAgger round {arm.rsplit('round', 1)[1]}" if "round" in arm else (
            f", DAgger round {len(rounds)}" if base == "residual" and rounds else "")  # fmt: skip
        subspace = ", potent U_k" if cfg.get("potent") else ""
        bound = ""
        if base == "residual":  # the bound the chosen candidate ran with (auto: from the site's spread)
            ran = next(c for c in d["candidates"] if c["config"] == cfg)["max_norm"]
            bound = ", unbounded" if ran >= 1000 else f", bound {ran:.3g}"
        return f"{base.replace('_', ' ')} ({cfg['site']}{subspace}{bound}{which})"

    arms = [a for a in rescue if a not in ("failing_points", "safe_points", "failing_episodes", "mcnemar")]
    arms.sort(key=lambda a: (a == "expert", a == "random", a.startswith("action"), a != "residual", a))
    lines = [
        "| arm | rescue (failing points) | harm (safe points) | McNemar p vs random: by episode (by point) |",
        "|---|---|---|---:|",
    ]
    rows = json.loads((RESULTS / f"{Path(name).stem}_rows.json").read_text())["rows"]
    failing = [r for r in rows if r["kind"] == "failing"]
    for arm in arms:
        harm = _rate(rescue[arm]["harm"]) if "harm" in rescue[arm] else "-"
        # from the rows: results files made before the by-episode test hold only the by-point one
        test = arm_mcnemar(failing, arm, "random") if arm not in ("random", "expert") else None
        p = "-" if test is None else f"{test['episodes']['p']:.2g} ({test['p']:.2g})"
        lines.append(f"| {label(arm)} | {_rate(rescue[arm]['rescue'])} | {harm} | {p} |")
    points = (f"{rescue['failing_points']} failing test points ({rescue['failing_episodes']} episodes), "
              f"{rescue['safe_points']} safe; correction on for {d['budget']} steps")  # fmt: skip
    return "\n".join([*lines, "", f"{points}. Rendered by `python benchmarks/results_page.py` from "
                       f"`benchmarks/results/{name}` (rows: `{Path(name).stem}_rows.json`)."])  # fmt: skip


def corruption_suite_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    lines = [
        "| family | pairs | base SR | rectifier SR | Delta SR [95%] | rescues / harms | "
        "pairs rectified (kept) | ceiling (clean) | share of headroom |",
        "|---|---:|---:|---:|---|---|---|---:|---:|",
    ]

    def order(item: tuple[str, dict]) -> tuple[bool, bool]:  # abstentions, then combinations, last
        family, r = item
        return (family.startswith("combined"), not r["rectified"] and family != "nominal")

    for family, r in sorted(d["families"].items(), key=order):
        kept = ", ".join(f"{k} {v}" for k, v in sorted((r.get("kept") or {}).items())) or "-"
        ceiling = "-" if r.get("ceiling_sr") is None else f"{r['ceiling_sr']:.2f}"
        share = "-" if r.get("share_of_headroom") is None else f"{r['share_of_headroom']:.2f}"
        short = family.removesuffix("/continuous")
        lines.append(
            f"| {short} | {r['n']} | {r['base_sr']:.2f} | {r['shield_sr']:.2f} | "
            f"{_delta(r['delta_sr'], r['delta_ci95'])} | {r['rescues']} / {r['harms']} | "
            f"{r['rectified']} ({kept}) | {ceiling} | {share} |"
        )
    first = d["seeds"]["first"]
    source = f"`benchmarks/results/{name}` (pairs: `corruption_suite_pairs.jsonl`)"
    note = f"Held-out seeds {first:,}+. Rendered by `python benchmarks/results_page.py` from {source}."
    return "\n".join([*lines, "", note])


def _closed_loop_row(label: str, r: dict, bold: bool = False) -> str:
    delta = _delta(r["delta_sr"], r["delta_ci95"])
    if bold:
        delta = f"**{delta}**"
    rectified = f"{r['rectified']} / {r['n']}" if r.get("rectified") is not None else "-"
    calls = "-" if r.get("policy_calls_per_step") is None else f"{r['policy_calls_per_step']:.2f}"
    return (f"| {label} | {r['n']} | {r['base_sr']:.2f} | {r['shield_sr']:.2f} | {delta} | {r['rescues']} / "
            f"{r['harms']} | {r['p_value']:.2g} | {rectified} | {r['fpr']:.3f} | {calls} |")  # fmt: skip


def view_rectification_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    lines = [
        "| family | pairs | base SR | shield SR | Delta SR [95%] | rescues / harms | McNemar p | "
        "pairs rectified | gate FPR | calls / step |",
        "|---|---:|---:|---:|---|---|---:|---|---:|---:|",
    ]
    for family, r in d["arms"]["view"].items():
        lines.append(_closed_loop_row(family, r, bold=r["delta_ci95"][0] > 0))
    every = d.get("pooled_perturbed")
    if every:
        delta = _delta(every["delta_sr"], every["delta_ci95"])
        lines.append(f"| all perturbed families | {every['n']} | | | {delta} | {every['rescues']} / "
                     f"{every['harms']} | {every['p_value']:.2g} | | | |")  # fmt: skip
    for family, r in d["arms"].get("shield", {}).items():
        lines.append(_closed_loop_row(f"{family}, the same shield without the rectifier", r))
    first = d["seeds"]["first"]
    source = f"`benchmarks/results/{name}`"
    note = f"Held-out seeds {first:,}+. Rendered by `python benchmarks/results_page.py` from {source}."
    return "\n".join([*lines, "", note])


def recovery_candidates_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    lines = [
        "| kind | site | U_k | k | safe weight | bound | val error at failing points (uncorrected) | "
        "val change at safe points | best epoch | chosen |",
        "|---|---|---|---:|---:|---|---|---:|---:|---|",
    ]
    chosen = d["chosen"]
    for c in d["candidates"]:
        cfg = c["config"]
        kind = cfg["kind"]
        residual = kind == "residual"
        subspace = (
            ("potent" + f" (rank {c['potent_rank']})" if cfg.get("potent") else "full") if residual else "-"
        )
        bound = ("unbounded" if c["max_norm"] >= 1000 else f"{c['max_norm']:.3g}") if residual else "-"
        picked = {k: v for k, v in chosen[kind].items() if k != "n_components"}
        mine = {k: v for k, v in cfg.items() if k != "n_components"}
        k = c.get("n_components", cfg["n_components"])
        error = f"{c['val_failing_error']:.3f} ({c['val_failing_error_uncorrected']:.3f})"
        lines.append(
            f"| {kind.replace('_', ' ')} | {cfg['site']} | {subspace} | {k} | {cfg['safe_weight']:g} | "
            f"{bound} | {error} | {c['val_safe_change']:.3f} | {c['best_epoch']} | "
            f"{'yes' if picked == mine else ''} |"
        )
    reach = d["reach"]
    note = (f"First-order reach of the expert's change of the executed actions at the {reach['points']} "
            f"val recoverable failing points through the chosen residual's site: {reach['site']:.2f}, "
            f"through its U_k: {reach['U_k']:.2f}. Rendered by `python benchmarks/results_page.py` from "
            f"`benchmarks/results/{name}`.")  # fmt: skip
    return "\n".join([*lines, "", note])


def recovery_rounds_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    lines = [
        "| round | points added (train / val) | expert succeeds from them | corrected branches' success "
        "from the training points (train / val) | retrained: val error (uncorrected) | val change at safe "
        "points |",
        "|---:|---|---:|---|---|---:|",
    ]
    for r in d["rounds"]:
        new, branch, val = r["new_points"], r["branch_success"], r["val"]
        lines.append(
            f"| {r['round']} | {new['train']} / {new['val']} | {r['expert_success_from_new']:.2f} | "
            f"{branch.get('train', float('nan')):.2f} / {branch.get('val', float('nan')):.2f} | "
            f"{val['val_failing_error']:.3f} ({val['val_failing_error_uncorrected']:.3f}) | "
            f"{val['val_safe_change']:.3f} |"
        )
    note = ("Round r's branches run the residual of round r - 1 (round 0: the val choice); its val figures "
            "are on the val points of the collection and of every round so far, so they grow harder with the "
            "rounds. Rendered by `python benchmarks/results_page.py` from "
            f"`benchmarks/results/{name}`.")  # fmt: skip
    return "\n".join([*lines, "", note])


def policy_eval_table() -> str:
    nominal = json.loads((RESULTS / "policy_eval_nominal50.json").read_text())
    families = json.loads((RESULTS / "policy_eval_families10.json").read_text())
    columns = [("nominal", nominal)] + [(f, families) for f in families["config"]["families"]]
    header = " | ".join(f"{f} ({d['config']['episodes']})" for f, d in columns)
    lines = [f"| task | {header} |", "|---|" + "---|" * len(columns)]
    tasks = nominal["config"]["tasks"]
    for task in tasks:
        cells = []
        for family, d in columns:
            r = d[family][task]
            cells.append(f"{r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [f"{np.mean([d[f][t]['success_rate'] for t in tasks]):.2f}" for f, d in columns]
    lines.append("| mean | " + " | ".join(means) + " |")
    note = (
        "Seeds from 500,000 (`vla-shield policy eval`). Rendered by `python benchmarks/results_page.py` "
        "from `benchmarks/results/policy_eval_nominal50.json` and `policy_eval_families10.json`."
    )
    return "\n".join([*lines, "", note])


def _ci(entry: dict, digits: int = 3, signed: bool = False) -> str:
    """A figure with its 95% interval where it has one: ``0.877 [0.829, 0.914]`` (``signed``: a margin,
    ``+0.009 [−0.019, +0.040]``)."""
    value, ci = entry["value"], entry.get("ci95")
    form = (lambda x: _signed(x, digits)) if signed else (lambda x: f"{x:.{digits}f}")
    return form(value) + (f" [{form(ci[0])}, {form(ci[1])}]" if ci else "")


def _verdict(target: dict | None) -> str:
    """A target of risk_quality*.json and whether it was met (with its interval, at every seed)."""
    if target is None:
        return ""
    if target["met"]:
        return f"{target['target']}: met"
    if target["point_met_at_every_seed"]:
        return f"{target['target']}: point met at every seed, **not** with its interval"
    return f"{target['target']}: **not met**"


LEARNED = ("safe_mlp", "safe_lstm", "linear_probe")  # the learned baselines of risk_quality*.json


def risk_seeds_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    seeds, targets = d["seeds"], d["targets"]

    def conformal(s: dict) -> str:
        c = s["conformal"]
        return "; ".join(f"{c[k]['tpr']:.2f} / {c[k]['fpr']:.2f}"
                         for k in ("risk_head_conformal", "safe_mlp", "safe_lstm"))  # fmt: skip

    rows = [
        ("risk head AUC time-matched", lambda s: _ci(s["auc_time_matched"]), "auc_time_matched"),
        ("risk head AUC pre-failure", lambda s: _ci(s["auc_prefailure"]), None),
        ("baseline: the episode step alone", lambda s: _ci(s["baselines"]["clock"]), None),
        ("baseline: (task, variant, step), gradient boosting", lambda s: _ci(s["baselines"]["context"]),
         None),
        ("margin over (task, variant, step)", lambda s: _ci(s["margin_over_context"], signed=True),
         "margin_over_context"),
        ("SAFE-style MLP / LSTM / linear probe, tuned like the head",
         lambda s: " / ".join(f"{s['baselines'][b]['value']:.3f}" for b in LEARNED), None),
        ("margin over the best of them",
         lambda s: f"{_ci(s['margin_over_best_learned'], signed=True)} ({s['best_learned_baseline']})",
         "margin_over_best_learned"),
        ("margin over the linear probe", lambda s: _ci(s["margins"]["linear_probe"], signed=True), None),
        ("calibration map chosen on val (cross-fitted ECE)", lambda s: s["calibration"]["method"], None),
        ("ECE after calibration, pre-failure steps", lambda s: _ci(s["ece_after_prefailure"]),
         "ece_after_prefailure"),
        ("ECE after calibration, all test steps", lambda s: _ci(s["ece_after_all"]), "ece_after_all"),
        ("gate chosen on val (delta_high): episode TPR",
         lambda s: f"{_ci(s['gate_episode_tpr'], 2)} ({s['gate_setting']['delta_high']:g})", None),
        ("its episode FPR on test (Wilson)", lambda s: _ci(s["gate_episode_fpr"]), "gate_episode_fpr"),
        ("its median lead before t_f (steps)", lambda s: f"{s['gate_median_lead_steps']['value']:.0f}",
         "gate_median_lead_steps"),
        ("mean AUC over failure types (unweighted)", lambda s: f"{s['wauc_types_mean']:.3f}", None),
        ("TTF Pearson r, pre-failure steps", lambda s: f"{s['ttf_pearson_prefailure']:.2f}", None),
        ("split conformal band (alpha 0.1), episode TPR / FPR: head; SAFE MLP; SAFE LSTM", conformal, None),
    ]  # fmt: skip
    lines = ["| figure | " + " | ".join(f"seed {i}" for i in range(len(seeds))) + " | target |",
             "|---|" + "---|" * len(seeds) + "---|"]  # fmt: skip
    for label, cell, target in rows:
        cells = " | ".join(cell(s) for s in seeds)
        lines.append(f"| {label} | {cells} | {_verdict(targets.get(target) if target else None)} |")
    types = ", ".join(f"{t} {v['episodes']}" for t, v in seeds[0]["by_type"].items())
    note = (f"Test split {d['split']['test']} episodes ({d['test_failures']} failures; by type: {types}), "
            "pre-failure steps, 95% bootstrap intervals over test episodes (Wilson for episode rates); three "
            "risk-head training seeds, every choice on validation. Rendered by `python "
            f"benchmarks/results_page.py` from `benchmarks/results/{name}`.")  # fmt: skip
    return "\n".join([*lines, "", note])


LOSS_NAMES = {"bce": "BCE", "ttf": "TTF", "ntxent": "NT-Xent"}


def risk_runs_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    lines = ["| Run | Losses | Inputs | AUC time-matched | AUC pre-failure | AUC all steps | TTF r "
             "pre-failure | Silhouette |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for run, r in d["table3"].items():
        inputs = "activations + step" if r["time_input"] else "activations"
        losses = " + ".join(LOSS_NAMES[x] for x in r["losses"])
        ttf = f"{r['ttf_pearson_prefailure']:.2f}".replace("-", "−")
        aucs = f"{r['auc_time_matched']:.3f} | {r['auc_prefailure']:.3f} | {r['auc']:.3f}"
        lines.append(f"| {run} | {losses} | {inputs} | {aucs} | {ttf} | {_signed(r['silhouette'])} |")
    note = ("The paper's Table 3 runs, training seed 0, the chosen inputs and loss weights, on the eval "
            "collection's test split. Rendered by `python benchmarks/results_page.py` from "
            f"`benchmarks/results/{name}`.")  # fmt: skip
    return "\n".join([*lines, "", note])


def closed_loop_arms_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    arms = {a: {r["perturbation"]: r for r in rows if r["task"] == "all"} for a, rows in d["arms"].items()}
    chosen = d["tuning"]["chosen"]
    lines = [
        f"| family | base SR (pairs) | {chosen} (chosen): Delta SR | rescues / harms | per-step FPR / TPR | "
        "calls / step (base) | paper-faithful: Delta SR (pairs) | handover ceiling: SR vs base, Delta SR | "
        f"always-on {chosen.split('@')[0]}: SR vs base, Delta SR (rescues / harms, calls / step) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for family, c in arms["chosen"].items():
        paper, hand, on = (arms[a][family] for a in ("paper", "handover", "always_on"))
        lines.append(
            f"| {family} | {c['base_sr']:.2f} ({c['n']}) | {_delta(c['delta_sr'], c['delta_ci95'])} | "
            f"{c['rescues']} / {c['harms']} | {c['fpr']:.3f} / {c['tpr']:.2f} | "
            f"{c['policy_calls_per_step']:.2f} ({c['base_policy_calls_per_step']:.2f}) | "
            f"{_delta(paper['delta_sr'], paper['delta_ci95'])} ({paper['n']}) | "
            f"{hand['shield_sr']:.2f} vs {hand['base_sr']:.2f}: "
            f"{_delta(hand['delta_sr'], hand['delta_ci95'])} | "
            f"{on['shield_sr']:.2f} vs {on['base_sr']:.2f}: {_signed(on['delta_sr'])} ({on['rescues']} / "
            f"{on['harms']}, {on['policy_calls_per_step']:.2f}) |"
        )
    seeds, pairs = d["evaluation_seeds"], d["evaluation_seeds"]["pairs_per_task_and_family"]
    note = (f"Held-out seeds {seeds['first']:,}+: the chosen shield on {pairs['chosen']} pairs per task and "
            f"family, the other arms on the first {pairs['others']}, base arms shared; chosen by "
            f"tune-shield's rule on tuning seeds {d['tuning']['seeds']['first']:,}+. Rendered by `python "
            f"benchmarks/results_page.py` from `benchmarks/results/{name}` (`python "
            "benchmarks/closed_loop.py`).")  # fmt: skip
    return "\n".join([*lines, "", note])


def env_check_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    success = d["expert_success"]
    families = [v.split("/")[0] for v in success]
    columns = [
        v.removesuffix("/continuous") if families.count(f) == 1 else v for v, f in zip(success, families)
    ]
    lines = ["| task | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for task in next(iter(success.values())):
        lines.append(
            f"| {task} | " + " | ".join(f"{success[v][task]['success_rate']:.2f}" for v in success) + " |"
        )
    note = (f"The scripted expert, {d['episodes']} episodes per cell from seed {d['seed']:,} (`vla-shield "
            f"env check --episodes {d['episodes']} --seed {d['seed']}`). Rendered by `python "
            f"benchmarks/results_page.py` from `benchmarks/results/{name}` (its `steps_per_s` were measured "
            "beside other work: speed figures come from `benchmarks/env_speed.py`).")  # fmt: skip
    return "\n".join([*lines, "", note])


PROBE_FILES = ("fill", "nsr", "onset_step", "min_degrees", "blur_range", "onset_ratio")


def _probe(name: str) -> dict:
    return json.loads((RESULTS / f"view_probe_{name}.json").read_text())


def _arm_srs(d: dict) -> str:
    return "; ".join(f"{arm} {a['success_rate']:.2f}" for arm, a in d["arms"].items())


def view_probes_table() -> str:
    fill, nsr, onset, turn, blur, ratio = (_probe(n) for n in PROBE_FILES)
    wrist = min(v["nominal"]["min"] for v in ratio["ratios"].values())
    blurred = max(v["2"]["max"] for v in ratio["ratios"].values())
    found = {k: v["finds_grid"] for k, v in blur["max_sigma"].items()}
    grid = "-".join(f"{g:g}" for g in (min(blur["grid"]), max(blur["grid"])))
    safe_low = [k for k, v in blur["min_sigma"].items() if v["safe"]]
    unturned = max(turn["largest_turn"]["nominal"], turn["largest_turn"]["image_blur"])

    def interval(d: dict) -> str:
        low, high = d["safe_interval"]
        return f"safe between {low:.3g} and {high:.3g}"

    rows = [
        ("fill (uncovered pixels of the turned-back wrist view)", fill, _arm_srs(fill), fill["chosen"],
         fill["shipped"]),
        ("nsr (the Wiener filter's least noise-to-signal ratio)", nsr, _arm_srs(nsr), f"{nsr['chosen']:g}",
         f"{nsr['shipped']:g}"),
        ("onset step of `image_blur/onset*`", onset, _arm_srs(onset), onset["chosen"], onset["shipped"]),
        ("min_degrees (a turn below it is left alone)", turn,
         f"largest estimate with no turn {unturned:.2f}°, "
         f"smallest under camera_shift {turn['smallest_turn']['camera_shift']:.1f}°: {interval(turn)}",
         f"{turn['chosen']:g}", f"{turn['shipped']:g}"),
        ("max_sigma / min_sigma (the blur search range, px)", blur,
         "finds every grid sigma (" + grid + " px) within 1 px: " +
         ", ".join(f"max {k} {'yes' if v else 'no'}" for k, v in found.items()) +
         "; min_sigma leaving every nominal image alone and looking at every grid sigma above it: " +
         ", ".join(safe_low), f"{blur['chosen']['max_sigma']:g} / {blur['chosen']['min_sigma']:g}",
         f"{blur['shipped']['max_sigma']:g} / {blur['shipped']['min_sigma']:g}"),
        ("onset_ratio (detail kept, chunk to chunk)", ratio,
         f"nominal ratios >= {wrist:.3f}, a 2 px blur leaves <= {blurred:.4f}: {interval(ratio)}",
         f"{ratio['chosen']:g}", f"{ratio['shipped']:g}"),
    ]  # fmt: skip
    lines = [
        "| setting | probe seeds | candidates: what each did | chosen | shipped |",
        "|---|---|---|---|---|",
    ]
    for label, d, outcome, chosen, shipped in rows:
        lines.append(f"| {label} | {d['seed']:,}+ | {outcome} | {chosen} | {shipped} |")
    note = (
        "Closed-loop probes: success rate over the tasks' probe episodes, the policy alone against it behind "
        "the rectifier alone; open-loop ones: what the rectifier estimates on first images or nominal "
        "rollouts. "
        "Rendered by `python benchmarks/results_page.py` from `benchmarks/results/view_probe_*.json` "
        "(`python benchmarks/view_probes.py`)."
    )
    return "\n".join([*lines, "", note])


def view_probe_table(name: str) -> str:
    d = json.loads((RESULTS / name).read_text())
    tasks = d["tasks"]
    lines = [
        "| arm | SR [95%] | "
        + " | ".join(tasks)
        + " | Delta SR vs the policy alone [95%] | rescues / harms | "
        "episodes rectified |",
        "|---|---|" + "---:|" * len(tasks) + "---|---|---:|",
    ]
    for arm, a in d["arms"].items():
        cells = " | ".join(f"{a['per_task'][t]['success_rate']:.2f}" for t in tasks)
        paired = (f"{_delta(a['delta_sr'], a['delta_ci95'])} | {a['rescues']} / {a['harms']}"
                  if "delta_sr" in a else "- | -")  # fmt: skip
        sr = f"{a['success_rate']:.2f} [{a['ci95'][0]:.2f}, {a['ci95'][1]:.2f}]"
        lines.append(f"| {arm} | {sr} | {cells} | {paired} | {a['rectified']} / {a['n']} |")
    per_task = d["arms"][next(iter(d["arms"]))]["per_task"][tasks[0]]["n"]
    what = d["what"][0].upper() + d["what"][1:]
    seeds = "held-out evaluation seeds" if d.get("heldout") else "probe seeds"
    versus = "".join(f" {d['choice']} against {other}: {_delta(v['delta_sr'], v['delta_ci95'])}, "
                     f"{v['rescues']} / {v['harms']} episodes, exact McNemar p = {v['p_value']:.2g}."
                     for other, v in d.get("choice_versus", {}).items())  # fmt: skip
    note = (f"{what}; {seeds} {d['seed']:,}+, {per_task} episodes per task and arm, the same seeds in "
            f"every arm. Chosen: {d['chosen']}.{versus} Rendered by `python benchmarks/results_page.py` "
            f"from `benchmarks/results/{name}` (`{d['command']}`).")  # fmt: skip
    return "\n".join([*lines, "", note])


def _success(entry: dict) -> str:
    low, high = entry["ci95"]
    return f"{entry['success_rate']:.2f} [{low:.2f}, {high:.2f}]"


def libero_policy_table() -> str:
    """The LIBERO SmolVLA (benchmarks/libero_policy.py): the curve over its kept checkpoints and its
    re-planning settings on validation layouts, then the chosen one on held-out evaluation layouts."""
    curve = json.loads((RESULTS / "libero_policy_curve.json").read_text())
    tasks = curve["tasks"]
    lines = [
        "| layouts | policy | n_action_steps | pooled [95%] | " + " | ".join(tasks) + " | episodes / task |",
        "|---|---|---:|---|" + "---:|" * len(tasks) + "---:|",
    ]

    def row(layouts: str, policy: str, k: str, r: dict, n: int) -> str:
        per = " | ".join(f"{r['per_task'][t]['success_rate']:.2f}" for t in tasks)
        return f"| {layouts} | {policy} | {k} | {_success(r['pooled'])} | {per} | {n} |"

    for name, r in curve["rows"].items():
        lines.append(row("validation 30-39", f"{curve['run']}/{name}", "8", r, curve["episodes_per_task"]))
    steps_file = RESULTS / "libero_policy_action_steps.json"
    sources = ["libero_policy_curve.json"]
    if steps_file.exists():
        steps = json.loads(steps_file.read_text())
        sources.append(steps_file.name)
        for k, r in sorted(steps["rows"].items(), key=lambda kv: int(kv[0])):
            lines.append(row("validation 30-39", steps["policy"], k, r, steps["episodes_per_task"]))
    final_file = RESULTS / "libero_policy_final.json"
    if final_file.exists():
        final = json.loads(final_file.read_text())
        sources.append(final_file.name)
        policy = f"{final['run']}/{final['policy'].split('/')[-1]}"
        lines.append(row("**evaluation 40-49**", policy, str(final["n_action_steps"]), final,
                         final["episodes_per_task"]))  # fmt: skip
    files = ", ".join(f"`benchmarks/results/{f}`" for f in sources)
    return "\n".join([*lines, "", f"Rendered by `python benchmarks/results_page.py` from {files}."])


TABLES = {
    "closed_loop": closed_loop_table,
    "policy_eval": policy_eval_table,
    "recovery_candidates": recovery_candidates_table,
    "recovery_rounds": recovery_rounds_table,
    "view_rectification": view_rectification_table,
    "corruption_suite": corruption_suite_table,
    "risk_head": risk_head_table,
    "recovery_rescue": recovery_rescue_table,
    "view_probes": view_probes_table,
    "view_probe": view_probe_table,
    "risk_seeds": risk_seeds_table,
    "risk_runs": risk_runs_table,
    "closed_loop_arms": closed_loop_arms_table,
    "env_check": env_check_table,
    "libero_policy": libero_policy_table,
}
REQUIRED = {"README.md": ("closed_loop", "risk_head")}
MARKER = re.compile(r"(<!-- results:(\w+)(?: ([\w.]+))? -->\n).*?(\n<!-- /results:\2 -->)", re.S)


def render(text: str, required: tuple[str, ...] = ()) -> str:
    """``text`` with every results block replaced by what the JSON renders now."""
    found = {m.group(2) for m in MARKER.finditer(text)}
    missing = [name for name in required if name not in found]
    if missing:
        raise ValueError(f"no <!-- results:{missing[0]} --> block")

    def table(m: re.Match) -> str:
        name, arg = m.group(2), m.group(3)
        if name not in TABLES:
            raise ValueError(f"unknown results table {name!r}; known: {', '.join(TABLES)}")
        return m.group(1) + (TABLES[name](arg) if arg else TABLES[name]()) + m.group(4)

    return MARKER.sub(table, text)


def pages() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", action="store_true", help="exit 1 where a page differs")
    args = parser.parse_args()
    stale = []
    for page in pages():
        text = page.read_text()
        rendered = render(text, REQUIRED.get(page.name, ()))
        if rendered != text:
            stale.append(page.relative_to(ROOT))
            if not args.check:
                page.write_text(rendered)
    if args.check and stale:
        print(f"{', '.join(map(str, stale))}: tables differ from benchmarks/results/; rerun this script")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
