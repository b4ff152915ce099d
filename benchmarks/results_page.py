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
  Wilson intervals, and each correction's exact McNemar p against the random control.
- ``view_rectification FILE``: a shield with view rectification against the policy alone per family
  (``benchmarks/view_rectification.py``), with the pooled perturbed families where the file has them and
  the same shield without the rectifier beside.
- ``policy_eval``: the shipped policy's success per task and family with Wilson intervals
  (``vla-shield policy eval``: ``policy_eval_nominal50.json`` and ``policy_eval_families10.json``).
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

from vlashield.stats import mcnemar_exact, paired_difference_interval

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"

# (results file, seed block, how its per-family "all tasks" rows are read): every block on which the
# quick demo's paper+view shield (shield id 1e07d5718c58c62c where the file records it) was evaluated
BLOCKS = (
    ("view_rectification_blur.json", 6_400_000, lambda d: d["arms"]["view"]),
    (
        "view_rectification_onset_families.json",
        6_800_000,
        lambda d: {r["perturbation"]: r for r in d["rows_without_onset"] if r["task"] == "all"},
    ),
)
FAMILIES = ("nominal", "action_noise", "joint_noise", "image_blur", "camera_shift")
REMEDY = {
    "image_blur": "view rectifier: deblurring",
    "camera_shift": "view rectifier: the wrist camera turned back",
}


def counts(row: dict) -> dict[str, int]:
    """A closed-loop row's paired counts."""
    n, rescues, harms = int(row["n"]), int(row["rescues"]), int(row["harms"])
    both = round(row["base_sr"] * n) - harms
    return {"both": both, "rescues": rescues, "harms": harms, "neither": n - both - rescues - harms}


def pooled(rows: list[dict]) -> dict:
    """The pooled figures of several blocks' rows of one family."""
    c = {k: sum(counts(r)[k] for r in rows) for k in ("both", "rescues", "harms", "neither")}
    n = sum(c.values())
    low, high = paired_difference_interval(c["both"], c["rescues"], c["harms"], c["neither"])
    return {"n": n, "base_sr": (c["both"] + c["harms"]) / n, "shield_sr": (c["both"] + c["rescues"]) / n,
            "delta": (c["rescues"] - c["harms"]) / n, "ci": (low, high), "rescues": c["rescues"],
            "harms": c["harms"], "p": mcnemar_exact(c["rescues"], c["harms"]),
            "rectified": sum(int(r.get("rectified") or 0) for r in rows)}  # fmt: skip


def _signed(x: float) -> str:
    return f"{x:+.2f}".replace("-", "−")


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
        "| arm | rescue (failing points) | harm (safe points) | McNemar p vs random |",
        "|---|---|---|---:|",
    ]
    for arm in arms:
        harm = _rate(rescue[arm]["harm"]) if "harm" in rescue[arm] else "-"
        p = rescue["mcnemar"].get(f"{arm} vs random", {}).get("p")
        lines.append(f"| {label(arm)} | {_rate(rescue[arm]['rescue'])} | {harm} | "
                     f"{'-' if p is None else f'{p:.2g}'} |")  # fmt: skip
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


TABLES = {
    "closed_loop": closed_loop_table,
    "policy_eval": policy_eval_table,
    "recovery_candidates": recovery_candidates_table,
    "recovery_rounds": recovery_rounds_table,
    "view_rectification": view_rectification_table,
    "corruption_suite": corruption_suite_table,
    "risk_head": risk_head_table,
    "recovery_rescue": recovery_rescue_table,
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
