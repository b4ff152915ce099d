"""The LIBERO SmolVLA's learning curve on validation layouts, and its success on evaluation layouts.

    python benchmarks/libero_policy.py curve --run RUN [--episodes 10] [--tasks T1,T2,...]
    python benchmarks/libero_policy.py final --policy smolvla:RUN/step_NNNNNN [--episodes 50]

``curve``: every policy a training run kept (``RUN/step_NNNNNN`` from ``policy train --keep-every``, then
``RUN/final`` once the run has finished; a run still training is measured on what it kept so far) on
nominal episodes from ``seeds.POLICY_TUNE``: LIBERO's tuning layouts (30-39 of each task's 50), never
used for demonstrations. Per task success with Wilson intervals, pooled success, and the chosen
checkpoint: the highest pooled success, the earlier on a tie. Resumable: a checkpoint already in the
results file is kept. ``benchmarks/results/libero_policy_curve.json``.

``final``: the chosen policy on ``seeds.POLICY_EVAL`` (evaluation layouts 40-49), nominal, ``--episodes``
per task. Targets (docs/lerobot.md): pooled >= 0.80 and every task >= 0.60, with intervals.
``benchmarks/results/libero_policy_final.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlashield import seeds
from vlashield.cli.common import task_list
from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
from vlashield.io import code_version, write_json
from vlashield.stats import SuccessRate

TASKS = ("libero_goal/1", "libero_goal/4", "libero_spatial/0", "libero_spatial/1")
CURVE = Path("benchmarks/results/libero_policy_curve.json")
FINAL = Path("benchmarks/results/libero_policy_final.json")


def nominal_success(policy: str, tasks: tuple[str, ...], episodes: int, seed: int, workers: int) -> dict:
    """Per task success (``success_rate``, ``ci95``, ``n``) and the pooled success over ``tasks``."""
    cfg = PolicyEvalConfig(policy=policy, tasks=tasks, families=("nominal",), episodes=episodes,
                           seed=seed, workers=workers)  # fmt: skip
    per_task = {t: r for t, r in evaluate_policy(cfg)["nominal"].items() if t != "mean"}
    wins = sum(round(r["success_rate"] * r["n"]) for r in per_task.values())
    pooled = SuccessRate(wins, sum(r["n"] for r in per_task.values())).to_dict()
    return {"per_task": per_task, "pooled": pooled, "policy": policy}


def curve(args: argparse.Namespace, code: dict) -> None:
    run = Path(args.run)
    steps = json.loads((run / "config.json").read_text())["steps"]
    done = json.loads((run / "checkpoint" / "trainer.json").read_text())["step"]
    kept = [*sorted(run.glob("step_*")), *([run / "final"] if done >= steps else [])]  # final: once trained
    found = json.loads(CURVE.read_text()) if CURVE.exists() else {}
    rows = found.get("rows", {}) if found.get("run") == run.name else {}  # the run's name: no machine path
    for folder in kept:
        if folder.name in rows or not (folder / "model.safetensors").exists():
            continue
        row = nominal_success(f"smolvla:{folder}", args.tasks, args.episodes, seeds.POLICY_TUNE.first,
                              args.workers)  # fmt: skip
        # the policy as RUN/<checkpoint>, without this machine's path; a resumed curve may span code versions
        rows[folder.name] = row | {"policy": f"smolvla:RUN/{folder.name}", "code": code}
        print(
            f"{folder.name}: pooled {row['pooled']['success_rate']:.2f} "
            + " ".join(f"{t} {r['success_rate']:.2f}" for t, r in row["per_task"].items()),
            flush=True,
        )
        chosen = max(rows, key=lambda k: (rows[k]["pooled"]["success_rate"], -list(rows).index(k)))
        write_json(CURVE, {"run": run.name, "tasks": list(args.tasks), "episodes_per_task": args.episodes,
                           "seed": seeds.POLICY_TUNE.first, "rows": rows, "chosen": chosen,
                           "code": code})  # fmt: skip


def final(args: argparse.Namespace, code: dict) -> None:
    result = nominal_success(args.policy, args.tasks, args.episodes, seeds.POLICY_EVAL.first, args.workers)
    rates = [r["success_rate"] for r in result["per_task"].values()]
    result |= {"seed": seeds.POLICY_EVAL.first, "episodes_per_task": args.episodes, "code": code,
               "target": {"pooled": 0.8, "per_task": 0.6},
               "met": result["pooled"]["success_rate"] >= 0.8 and min(rates) >= 0.6}  # fmt: skip
    write_json(FINAL, result)
    print(json.dumps({k: result[k] for k in ("pooled", "met")}))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="what", required=True)
    for name, episodes in (("curve", 10), ("final", 50)):
        p = sub.add_parser(name)
        p.add_argument("--tasks", type=task_list, default=TASKS)
        p.add_argument("--episodes", type=int, default=episodes, help="nominal episodes per task")
        p.add_argument("--workers", type=int, default=2)
    sub.choices["curve"].add_argument("--run", required=True, help="a policy train run folder")
    sub.choices["final"].add_argument("--policy", required=True, help="the chosen smolvla:PATH")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    (curve if args.what == "curve" else final)(args, code)


if __name__ == "__main__":
    main()
