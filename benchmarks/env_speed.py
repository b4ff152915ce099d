"""Rendering speed of the benchmarks, measured in one run.

    python benchmarks/env_speed.py [--image-size 96] [--steps 300] [--out benchmarks/results/env_speed.json]
    python benchmarks/env_speed.py --env libero [--sizes 64,128] [--episodes 3] [--look-every 8] --out F

Meta-World: control steps/s with a camera image every step, with and without the fast render settings
(no shadows, reflections, multisampling); target >= 80 steps/s per core at 96x96 with the fast settings.

LIBERO (``--env libero``): the scripted bowl expert's episodes on ``libero_goal/1``, three arms
alternating episode by episode in one process, at each image size: ``before``, the code before this
round (the scene rebuilt at every reset, robosuite's default, and both cameras rendered at every step,
as the closed loop's pairing digests did); ``reused``, the scene reused and still rendered every step;
``looked``, the scene reused and rendered only on the steps a policy looks (every ``--look-every``
steps: a chunked policy's new chunks, 8 for the shipped SmolVLA's ``n_action_steps``; the digests no
longer render). Reset, physics and render seconds, episodes per hour of one core, each arm's ratio to
``before``. Target: episodes per hour at least doubled at the chosen image size. One process = one core.
Results: ``env_speed_libero.json`` (before against reused only), ``env_speed_libero_looked.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from vlashield.envs import DEFAULT_TASKS, GL_BACKEND, EnvConfig
from vlashield.io import code_version, write_json
from vlashield.rollout.check import measure_steps_per_s
from vlashield.seeds import CHECK

LIBERO_TASK = "libero_goal/1"


def libero_episode(env, seed: int, look_every: int) -> dict[str, float]:
    """One expert episode with both cameras read every ``look_every`` steps: reset / physics / render
    seconds, steps, success."""
    from vlashield.policies.scripted import scripted_expert

    expert = scripted_expert(LIBERO_TASK)
    start = time.perf_counter()
    obs, _ = env.reset(seed)
    expert.reset(seed)
    times = {"reset_s": time.perf_counter() - start, "physics_s": 0.0, "render_s": 0.0}
    done, steps, success = False, 0, False
    while not done:
        start = time.perf_counter()
        if steps % look_every == 0:
            dict(obs["images"])  # both cameras, as a policy or a recording reads them
        times["render_s"] += time.perf_counter() - start
        start = time.perf_counter()
        obs, _, success, truncated, _ = env.step(expert.select_action(obs))
        times["physics_s"] += time.perf_counter() - start
        steps += 1
        done = success or truncated
    return times | {"steps": steps, "success": bool(success)}


def libero_speed(sizes: list[int], episodes: int, look_every: int) -> dict:
    """The module doc's LIBERO comparison: per image size, each arm's means and episodes per hour."""
    from dataclasses import replace

    from vlashield.envs.libero_env import LiberoConfig, LiberoTaskEnv

    suite, _, index = LIBERO_TASK.partition("/")
    rows = {}
    for size in sizes:
        config = LiberoConfig(suite, int(index), image_size=size)
        reused = LiberoTaskEnv(config)
        arms = {"before": (LiberoTaskEnv(replace(config, reuse_scene=False)), 1), "reused": (reused, 1),
                "looked": (reused, look_every)}  # fmt: skip
        runs: dict[str, list[dict]] = {arm: [] for arm in arms}
        for k in range(episodes):  # alternating, so that every arm sees the same machine load
            for arm, (env, every) in arms.items():
                runs[arm].append(libero_episode(env, CHECK.first + k, every))
        row = {}
        for arm, eps in runs.items():
            total = sum(e["reset_s"] + e["physics_s"] + e["render_s"] for e in eps)
            steps = sum(e["steps"] for e in eps)
            row[arm] = {
                "reset_s": float(np.mean([e["reset_s"] for e in eps])),
                "physics_ms_per_step": 1e3 * sum(e["physics_s"] for e in eps) / steps,
                "render_ms_per_step": 1e3 * sum(e["render_s"] for e in eps) / steps,
                "steps_per_episode": steps / len(eps),
                "success": sum(e["success"] for e in eps) / len(eps),
                "episodes_per_hour": 3600 * len(eps) / total,
            }
        before = row["before"]["episodes_per_hour"]
        row["ratio"] = {arm: row[arm]["episodes_per_hour"] / before for arm in ("reused", "looked")}
        rows[str(size)] = row
        print(f"{size:4d} px  before {before:6.0f} /h  reused x{row['ratio']['reused']:.2f}  "
              f"looked x{row['ratio']['looked']:.2f}")  # fmt: skip
        for env in {id(env): env for env, _ in arms.values()}.values():
            env.close()
    return {"task": LIBERO_TASK, "episodes_per_arm": episodes, "cameras": "agentview, robot0_eye_in_hand",
            "look_every": look_every, "per_size": rows, "target_ratio": 2.0}  # fmt: skip


def main() -> None:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--env", choices=("metaworld", "libero"), default="metaworld")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--steps", type=int, default=300, help="timed steps per task with fast settings")
    parser.add_argument("--slow-steps", type=int, default=60, help="timed steps, default settings")
    parser.add_argument("--sizes", default="64,128", help="LIBERO: image sizes (px)")
    parser.add_argument("--episodes", type=int, default=3, help="LIBERO: expert episodes per arm and size")
    parser.add_argument("--look-every", type=int, default=8, help="LIBERO: steps between a policy's looks")
    parser.add_argument("--out", default=None, help="default benchmarks/results/env_speed[_libero].json")
    args = parser.parse_args()

    if args.env == "libero":
        result = libero_speed([int(s) for s in args.sizes.split(",")], args.episodes, args.look_every)
        result |= {"renderer": GL_BACKEND, "machine": platform.processor() or platform.machine(),
                   "code": code_version()}  # fmt: skip
        write_json(args.out or "benchmarks/results/env_speed_libero_looked.json", result)
        return
    rows = {}
    for task in DEFAULT_TASKS:
        fast = measure_steps_per_s(EnvConfig(task=task, image_size=args.image_size), args.steps)
        slow = measure_steps_per_s(
            EnvConfig(task=task, image_size=args.image_size, fast_render=False), args.slow_steps
        )
        physics = measure_steps_per_s(EnvConfig(task=task, render=False), args.steps)
        rows[task] = {"fast": fast, "default": slow, "speedup": fast / slow, "physics_only": physics}
        print(f"{task:13s} fast {fast:6.1f} default {slow:5.1f} x{fast / slow:4.1f} physics {physics:.0f}")
    fast_all = [r["fast"] for r in rows.values()]
    result = {
        "renderer": GL_BACKEND,
        "image_size": args.image_size,
        "machine": platform.processor() or platform.machine(),
        "per_task": rows,
        "min_fast_steps_per_s": min(fast_all),
        "mean_fast_steps_per_s": sum(fast_all) / len(fast_all),
        "mean_speedup": sum(r["speedup"] for r in rows.values()) / len(rows),
        "target_steps_per_s": 80.0,
        "meets_target": min(fast_all) >= 80.0,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "per_task"}, indent=2))
    write_json(args.out or "benchmarks/results/env_speed.json", result)


if __name__ == "__main__":
    main()
