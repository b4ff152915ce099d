"""Rendering speed of the embedded benchmark: control steps/s with a camera image every step, with and
without the fast render settings (no shadows, reflections, multisampling), measured in one run.

    python benchmarks/env_speed.py [--image-size 96] [--steps 300] [--out benchmarks/results/env_speed.json]

Target (issue 2): >= 80 steps/s per core at 96x96 with the fast settings. One process = one core.
"""

from __future__ import annotations

import argparse
import json
import platform

from vlashield.envs import DEFAULT_TASKS, GL_BACKEND, EnvConfig
from vlashield.io import write_json
from vlashield.rollout.check import measure_steps_per_s


def main() -> None:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--steps", type=int, default=300, help="timed steps per task with fast settings")
    parser.add_argument("--slow-steps", type=int, default=60, help="timed steps, default settings")
    parser.add_argument("--out", default="benchmarks/results/env_speed.json")
    args = parser.parse_args()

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
    write_json(args.out, result)


if __name__ == "__main__":
    main()
