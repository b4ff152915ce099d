"""Collection throughput and storage size: one worker vs two, measured in one run.

    python benchmarks/collect_speed.py [--episodes 16] [--out benchmarks/results/collect_speed.json]

Throughput counts control steps with six-site capture, labelling and writing (images off), timed by the
workers themselves (Ray start-up excluded): per worker = its steps / its busy seconds; pool throughput =
all steps / (last finish - first start). Targets: >= 40 steps/s per worker; 2 workers >= 1.7x
one. Size: stored activation bytes per step per site against the raw float16 size (compression ratio).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from collections import defaultdict

from vlashield import seeds
from vlashield.io import code_version, write_json
from vlashield.rollout.collect import CollectConfig, collect
from vlashield.rollout.dataset import RolloutDataset


def measure(cfg: CollectConfig, workers: int, out: str) -> dict:
    rows = collect(cfg, out, workers=workers)
    busy, steps = defaultdict(float), defaultdict(int)
    for r in rows:
        busy[r["shard"]] += r["finished_at"] - r["started_at"]
        steps[r["shard"]] += r["length"]
    wall = max(r["finished_at"] for r in rows) - min(r["started_at"] for r in rows)
    return {
        "workers": workers,
        "episodes": len(rows),
        "steps": sum(steps.values()),
        "per_worker_steps_per_s": {s: steps[s] / busy[s] for s in steps},
        "pool_steps_per_s": sum(steps.values()) / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=16, help="episodes per measurement")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--out", default="benchmarks/results/collect_speed.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    tasks = ("pick-place", "push", "drawer-open", "door-open", "button-press")
    variants = {
        "nominal": 1,
        "action_noise/continuous": 1,
        "image_blur/intermittent100": 1,
        "joint_noise/intermittent": 1,
    }
    per_task = max(1, args.episodes // (len(tasks) * len(variants)))
    cfg = CollectConfig(
        policy=args.policy,
        tasks=tasks,
        variants={v: per_task for v in variants},
        seed=seeds.COLLECT_SPEED.first,
    )
    with tempfile.TemporaryDirectory() as tmp:
        one = measure(cfg, 1, f"{tmp}/w1")
        two = measure(dataclasses.replace(cfg, seed=cfg.seed + 1000), 2, f"{tmp}/w2")
        ds = RolloutDataset(f"{tmp}/w1")
        width = sum(ds.sites.values()) / len(ds.sites)
        stored = ds.info()["activation_bytes_per_step_per_site"]
    raw = 2 * width  # float16
    per_worker_one = next(iter(one["per_worker_steps_per_s"].values()))
    result = {
        "one_worker": one,
        "two_workers": two,
        "per_worker_steps_per_s": per_worker_one,
        "scaling_2_vs_1": two["pool_steps_per_s"] / one["pool_steps_per_s"],
        "activation_bytes_per_step_per_site": {"stored": stored, "raw_float16": raw, "raw_float32": 2 * raw},
        "compression_ratio_vs_float16": raw / stored,
        "targets": {"per_worker_steps_per_s": 40.0, "scaling_2_vs_1": 1.7, "stored_vs_raw_float16_max": 1.1},
    }
    result["meets_targets"] = (
        per_worker_one >= 40.0 and result["scaling_2_vs_1"] >= 1.7 and stored <= 1.1 * raw
    )
    print(json.dumps(result, indent=2))
    result["code"] = code
    write_json(args.out, result)


if __name__ == "__main__":
    main()
