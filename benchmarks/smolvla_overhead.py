"""Shield overhead on a SmolVLA, as ratios to the bare SmolVLA's step measured in the same run.

    python benchmarks/smolvla_overhead.py [--size base|tiny] [--device cpu|cuda] [--rounds 3] [--out F]

The policy is LeRobot's SmolVLA built offline with random weights (``vlashield.policies.smolvla.offline``;
``base``: SmolVLA-base's dimensions, ~450 M parameters, chunk 50 = n_action_steps, 10 Euler steps). The
shield's parts come from the real Phase 1/2 code (probe, risk head, subspace and conceptors, flow: one
epoch each) run on a synthetic dataset with the policy's fingerprint and capture-site widths, so they cost
what trained ones cost. One fixed observation (random images at the checkpoint's size), one torch thread
on the CPU; modes and timing as in shield_overhead.py (``time_modes``): ``bare``, ``inactive`` (capture +
streaming risk, the gate never enters), ``residual`` (always on), ``resample_N`` (N candidates sharing
one prefix pass). Targets: inactive <= 1.05 x bare, residual <= 1.10 x bare. Needs
``vla-shield[lerobot]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch

from shield_overhead import time_modes
from vlashield.correction.phase2 import run_fit_subspace, run_train_flow
from vlashield.correction.training import FlowConfig
from vlashield.io import code_version, write_json
from vlashield.policies.smolvla import BASE, TINY, offline_smolvla
from vlashield.risk.phase1 import run_probe, run_train
from vlashield.risk.training import RiskTrainConfig
from vlashield.rollout.synthetic import write_synthetic_rollouts
from vlashield.shield import ActuatorConfig, ShieldConfig, ShieldGateConfig, build_shield


def phase12_run(policy, folder: Path) -> Path:
    """A Phase 1/2 run for ``policy`` from synthetic episodes (module doc)."""
    widths = {policy.sites[s].width for s in policy.capture_sites}
    if len(widths) != 1:
        raise ValueError(f"capture sites of one width expected, got {widths}")
    data = write_synthetic_rollouts(
        folder / "data",
        n_episodes=24,
        sites=tuple(policy.capture_sites),
        width=widths.pop(),
        policy_fingerprint=policy.fingerprint(),
    )
    run = folder / "run"
    run_probe(data, run)
    run_train(data, run, RiskTrainConfig(max_epochs=1))
    run_fit_subspace(data, run)
    run_train_flow(data, run, FlowConfig(max_epochs=1))
    return run


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", choices=("base", "tiny"), default="base")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--rounds", type=int, default=3, help="timed chunks per mode")
    parser.add_argument("--samples", default="2,4", help="N of the resample modes")
    parser.add_argument("--out", default="benchmarks/results/smolvla_overhead.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    torch.set_num_threads(1)
    cfg = BASE if args.size == "base" else TINY
    with tempfile.TemporaryDirectory() as tmp:
        policy = offline_smolvla(cfg, Path(tmp) / "policy", args.device)
        run = phase12_run(policy, Path(tmp))
        rng = np.random.default_rng(0)
        obs = {
            "images": {
                c: rng.integers(0, 255, (cfg.image_size, cfg.image_size, 3), np.uint8) for c in cfg.cameras
            },
            "state": np.zeros(cfg.state_dim, np.float32),
            "instruction": "push the puck to the goal",
            "task": "push",  # the synthetic episodes' task, which the flow is conditioned on
        }

        def shield(gate: ShieldGateConfig, actuators: tuple[str, ...], n: int = 4):
            return build_shield(
                run, policy, ShieldConfig(gate, ActuatorConfig(actuators=actuators, num_samples=n))
            )

        never, on = ShieldGateConfig(persistence=10**9), ShieldGateConfig(always_on=True)
        actors = {
            "bare": policy,
            "inactive": shield(never, ("residual",)),
            "residual": shield(on, ("residual",)),
            **{f"resample_{n}": shield(on, ("resample",), int(n)) for n in args.samples.split(",")},
        }
        result = time_modes(actors, obs, args.rounds, {"inactive": 1.05, "residual": 1.10})
    parameters = sum(p.numel() for p in policy.model.parameters())
    result = {
        "policy": f"SmolVLA {args.size} dims, random weights ({parameters / 1e6:.1f} M parameters)",
        "device": args.device if args.device == "cpu" else torch.cuda.get_device_name(),
        "machine": platform.processor() or platform.machine(),
        "chunk_size": policy.chunk_shape[0],
        "n_action_steps": policy.n_action_steps,
        "num_steps": policy.lerobot_config.num_steps,
        "capture_sites": policy.capture_sites,
        "chunk_ms_bare": result["step_ms"]["bare"] * policy.n_action_steps,
        **result,
    }
    print(json.dumps(result, indent=2))
    result["code"] = code
    write_json(args.out, result)


if __name__ == "__main__":
    main()
