"""TinyVLA inference time per environment step on one CPU thread, bare and with six-site capture.

    python benchmarks/policy_speed.py [--policy DIR] [--chunks 40] [--out FILE.json]

Per-step time = chunk time / n_action_steps (the action queue computes one chunk every n_action_steps
steps), rendering excluded. Target: <= 15 ms per step including capture of six expert sites;
the capture overhead is reported as a ratio to the bare step, measured in the same run, interleaved.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from vlashield.envs import EnvConfig, MetaWorldTaskEnv
from vlashield.io import code_version, write_json
from vlashield.policies.tinyvla import PRETRAINED_DIR, TinyVLAPolicy


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default=str(PRETRAINED_DIR))
    parser.add_argument("--chunks", type=int, default=40, help="timed chunks per mode")
    parser.add_argument("--out", default="benchmarks/results/policy_speed.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    torch.set_num_threads(1)

    policy = TinyVLAPolicy.from_pretrained(args.policy)
    cfg = policy.config
    env = MetaWorldTaskEnv(EnvConfig(task="push", cameras=cfg.cameras, image_size=cfg.image_size))
    obs, _ = env.reset(0)
    obs = {**obs, "images": dict(obs["images"])}  # render now: the benchmark times the policy only
    env.close()
    for _ in range(5):
        policy.predict_action_chunk(obs)

    times: dict[str, list[float]] = {"bare": [], "capture": []}
    for _ in range(args.chunks):  # interleaved, so both modes see the same machine load
        for mode in times:
            start = time.perf_counter()
            if mode == "bare":
                policy.predict_action_chunk(obs)
            else:
                with policy.read(policy.capture_sites):
                    policy.predict_action_chunk(obs)
            times[mode].append(time.perf_counter() - start)
    chunk_ms = {m: 1e3 * float(np.median(t)) for m, t in times.items()}
    step_ms = {m: v / cfg.n_action_steps for m, v in chunk_ms.items()}
    result = {
        "threads": torch.get_num_threads(),
        "n_action_steps": cfg.n_action_steps,
        "num_denoise_steps": cfg.num_steps,
        "chunk_ms": chunk_ms,
        "step_ms": step_ms,
        "capture_overhead_ratio": chunk_ms["capture"] / chunk_ms["bare"],
        "capture_sites": policy.capture_sites,
        "target_step_ms": 15.0,
        "meets_target": step_ms["capture"] <= 15.0,
    }
    print(json.dumps(result, indent=2))
    result["code"] = code
    write_json(args.out, result)


if __name__ == "__main__":
    main()
