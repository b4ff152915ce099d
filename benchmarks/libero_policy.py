"""The LIBERO SmolVLA's learning curve on validation layouts, and its success on evaluation layouts.

    python benchmarks/libero_policy.py curve --run RUN [--episodes 10] [--tasks T1,T2,...] [--result FILE]
    python benchmarks/libero_policy.py steps --folder RUN/step_NNNNNN [--values 2,4,8,16] [--episodes 10]
    python benchmarks/libero_policy.py final --folder RUN/step_NNNNNN --action-steps K [--episodes 50]
    python benchmarks/libero_policy.py ship --folder RUN/step_NNNNNN --action-steps K

``curve``: every policy a training run kept (``RUN/step_NNNNNN`` from ``policy train --keep-every``, then
``RUN/final`` once the run has finished; a run still training is measured on what it kept so far) on
nominal episodes from ``seeds.POLICY_TUNE``: LIBERO's tuning layouts (30-39 of each task's 50), never
used for demonstrations. Per task success with Wilson intervals, pooled success, and the chosen
checkpoint: the highest pooled success, the earlier on a tie. Resumable: a checkpoint already in the
results file is kept. ``benchmarks/results/libero_policy_curve.json`` (``--result``: another run's file).

``steps``: one kept policy re-planning every k actions (``n_action_steps``, each of ``--values``; the
chunk stays the trained one's) on the same validation episodes, each as a policy folder of its own
(``RUN/action_steps/<checkpoint>-k<k>``: the checkpoint's files linked, its ``config.json`` with ``k``),
and the chosen k: the highest pooled success, on a tie the larger k (fewer chunk computations).
Resumable. ``benchmarks/results/libero_policy_action_steps.json``.

``ship``: the chosen checkpoint, re-planning every ``K`` actions, copied into the package as
``load_policy("smolvla-libero")`` (``vlashield/policies/smolvla/pretrained_libero``): its VLM files named
relative to the folder, no machine path, and ``vlashield.json`` saying what it is and where it was chosen.

``final``: the chosen policy on ``seeds.POLICY_EVAL`` (evaluation layouts 40-49), nominal, ``--episodes``
per task. Targets (docs/lerobot.md): pooled >= 0.80 and every task >= 0.60, with intervals.
``benchmarks/results/libero_policy_final.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from vlashield import seeds
from vlashield.cli.common import task_list
from vlashield.evaluation.policy_eval import PolicyEvalConfig, evaluate_policy
from vlashield.io import code_version, write_json
from vlashield.stats import SuccessRate

TASKS = ("libero_goal/1", "libero_goal/4", "libero_spatial/0", "libero_spatial/1")
CURVE = Path("benchmarks/results/libero_policy_curve.json")
FINAL = Path("benchmarks/results/libero_policy_final.json")
ACTION_STEPS = Path("benchmarks/results/libero_policy_action_steps.json")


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
    # final: once trained, unless kept as the last step's folder too (the same weights)
    final = done >= steps and not (run / f"step_{steps:06d}").exists()
    kept = [*sorted(run.glob("step_*")), *([run / "final"] if final else [])]
    result = Path(args.result)
    found = json.loads(result.read_text()) if result.exists() else {}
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
        write_json(result, {"run": run.name, "tasks": list(args.tasks), "episodes_per_task": args.episodes,
                           "seed": seeds.POLICY_TUNE.first, "rows": rows, "chosen": chosen,
                           "code": code})  # fmt: skip


def replanning_every(folder: Path, k: int) -> Path:
    """``folder``'s policy acting on the first ``k`` actions of each chunk: a folder beside the run's
    checkpoints whose ``config.json`` says ``n_action_steps = k``, every other file linked."""
    variant = folder.parent / "action_steps" / f"{folder.name}-k{k}"
    variant.mkdir(parents=True, exist_ok=True)
    for item in folder.iterdir():
        if item.name != "config.json" and not (variant / item.name).exists():
            (variant / item.name).symlink_to(item.resolve(), target_is_directory=item.is_dir())
    config = json.loads((folder / "config.json").read_text())
    if not 1 <= k <= config["chunk_size"]:
        raise ValueError(f"n_action_steps {k} is outside 1..{config['chunk_size']} (the chunk size)")
    write_json(variant / "config.json", config | {"n_action_steps": k})
    return variant


def action_steps(args: argparse.Namespace, code: dict) -> None:
    folder = Path(args.folder).resolve()
    name = f"RUN/{folder.name}"  # without this machine's path
    found = json.loads(ACTION_STEPS.read_text()) if ACTION_STEPS.exists() else {}
    rows = found.get("rows", {}) if found.get("policy") == f"{folder.parent.name}/{folder.name}" else {}
    for k in args.values:
        if str(k) in rows:
            continue
        row = nominal_success(f"smolvla:{replanning_every(folder, k)}", args.tasks, args.episodes,
                              seeds.POLICY_TUNE.first, args.workers)  # fmt: skip
        rows[str(k)] = row | {"policy": f"smolvla:{name} with n_action_steps={k}", "code": code}
        print(f"n_action_steps {k}: pooled {row['pooled']['success_rate']:.2f}", flush=True)
        # the highest pooled success; on a tie the larger k (fewer chunk computations)
        chosen = max(rows, key=lambda k: (rows[k]["pooled"]["success_rate"], int(k)))
        write_json(ACTION_STEPS, {"policy": f"{folder.parent.name}/{folder.name}", "tasks": list(args.tasks),
                                  "episodes_per_task": args.episodes, "seed": seeds.POLICY_TUNE.first,
                                  "rows": rows, "chosen": int(chosen), "code": code})  # fmt: skip


def ship(args: argparse.Namespace, code: dict) -> None:
    from vlashield.policies.smolvla import PRETRAINED_LIBERO

    folder = Path(args.folder).resolve()
    if PRETRAINED_LIBERO.exists():
        shutil.rmtree(PRETRAINED_LIBERO)
    shutil.copytree(replanning_every(folder, args.action_steps), PRETRAINED_LIBERO)  # links followed
    config = json.loads((PRETRAINED_LIBERO / "config.json").read_text())
    write_json(PRETRAINED_LIBERO / "config.json", config | {"vlm_model_name": "vlm"})  # relative: its own
    processor = json.loads((PRETRAINED_LIBERO / "policy_preprocessor.json").read_text())
    for step in processor["steps"]:
        if "tokenizer_name" in step["config"]:
            step["config"]["tokenizer_name"] = "vlm"
    write_json(PRETRAINED_LIBERO / "policy_preprocessor.json", processor)
    declared = json.loads((folder / "vlashield.json").read_text())
    write_json(PRETRAINED_LIBERO / "vlashield.json", declared | {
        "policy": f"smolvla:{folder.parent.name}/{folder.name} with n_action_steps={args.action_steps}",
        "chosen_on": [str(CURVE), str(ACTION_STEPS)], "code": code})  # fmt: skip
    print(f"shipped to {PRETRAINED_LIBERO}")


def final(args: argparse.Namespace, code: dict) -> None:
    folder = Path(args.folder).resolve()
    policy = f"smolvla:{replanning_every(folder, args.action_steps)}"
    result = nominal_success(policy, args.tasks, args.episodes, seeds.POLICY_EVAL.first, args.workers)
    rates = [r["success_rate"] for r in result["per_task"].values()]
    result |= {"policy": f"smolvla:RUN/{folder.name}", "run": folder.parent.name,  # no machine path
               "n_action_steps": args.action_steps,
               "seed": seeds.POLICY_EVAL.first, "episodes_per_task": args.episodes, "code": code,
               "target": {"pooled": 0.8, "per_task": 0.6},
               "met": result["pooled"]["success_rate"] >= 0.8 and min(rates) >= 0.6}  # fmt: skip
    write_json(FINAL, result)
    print(json.dumps({k: result[k] for k in ("pooled", "met")}))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="what", required=True)
    for name, episodes in (("curve", 10), ("steps", 10), ("final", 50)):
        p = sub.add_parser(name)
        p.add_argument("--tasks", type=task_list, default=TASKS)
        p.add_argument("--episodes", type=int, default=episodes, help="nominal episodes per task")
        p.add_argument("--workers", type=int, default=2)
    sub.choices["curve"].add_argument("--run", required=True, help="a policy train run folder")
    sub.choices["curve"].add_argument("--result", default=str(CURVE), help="the curve's results file")
    sub.choices["steps"].add_argument("--folder", required=True, help="a kept policy folder RUN/step_N")
    sub.choices["steps"].add_argument("--values", type=lambda s: [int(k) for k in s.split(",")],
                                      default=[2, 4, 8, 16], help="n_action_steps to try")  # fmt: skip
    for chosen in (sub.choices["final"], sub.add_parser("ship")):
        chosen.add_argument("--folder", required=True, help="the chosen kept policy folder RUN/step_N")
        chosen.add_argument("--action-steps", type=int, required=True, help="the chosen n_action_steps")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    {"curve": curve, "steps": action_steps, "final": final, "ship": ship}[args.what](args, code)


if __name__ == "__main__":
    main()
