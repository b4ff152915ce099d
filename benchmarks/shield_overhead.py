"""Shield overhead per control step, as ratios to the bare policy's step measured in the same run.

    python benchmarks/shield_overhead.py --run RUN [--steps 200] [--out FILE.json]

One fixed rendered observation, one torch thread; per mode, ``--steps`` consecutive ``select_action``
calls (the bare policy computes a chunk every n_action_steps of them), modes interleaved in rounds of
one chunk so that every mode sees the same machine load; the median over rounds of the per-step mean.
Modes: ``bare`` (the policy alone), ``inactive`` (shield, gate never enters: capture + streaming risk),
``residual`` (always on: the flow's correction for every chunk), ``replan`` (a chunk every step),
``resample_N`` (best of N candidates for every chunk), ``view`` (the inactive shield with view
rectification of the wrist camera, which the observation shows turned: camera_shift's first image of the
episode; its once-per-episode calibration falls in the warm-up, is left out of its own time, and is
reported apart as ``view_calibration_ms``, the median over five more episodes' first steps), ``view_blur``
(the same shield on image_blur's first image: both cameras deblurred for every chunk), ``view_onset``
(the ``view`` shield looking for a blur's onset at every chunk step, ``ViewConfig.onset_ratio`` 0.05, on
camera_shift's image: sharp, so only the check's cost), ``view_watching`` (the rectifier on a nominal
image: it finds nothing and passes the images through), ``view_light`` and ``view_noise`` (brightness's
and gaussian_noise's first images: the light undone, the noise taken out, for every chunk).
Targets: inactive <= 1.05 x bare, residual <= 1.20 x bare; view_watching <= 1.05 x
inactive; resample and the acting view modes reported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np
import torch

from vlashield.io import code_version, write_json
from vlashield.policies.factory import load_policy
from vlashield.rectification.view import ViewConfig, ViewRectifier, fit_view
from vlashield.rollout.episode import EpisodeEnvs
from vlashield.shield import ActuatorConfig, Shield, ShieldConfig, ShieldGateConfig, build_shield


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", required=True, help="Phase 1/2 run folder (risk head, corrector, flows)")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--steps", type=int, default=200, help="timed control steps per mode")
    parser.add_argument("--out", default="benchmarks/results/shield_overhead.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    torch.set_num_threads(1)

    policy = load_policy(args.policy)
    families = ("camera_shift", "image_blur", "nominal", "brightness", "gaussian_noise")
    obs, blurred, nominal, dim, noisy = (first_observation(policy, family) for family in families)

    def shield(gate: ShieldGateConfig, actuators: tuple[str, ...], n: int = 4):
        return build_shield(
            args.run, policy, ShieldConfig(gate, ActuatorConfig(actuators=actuators, num_samples=n))
        )

    never, on = ShieldGateConfig(persistence=10**9), ShieldGateConfig(always_on=True)
    actors = {
        "bare": policy,
        "inactive": shield(never, ("residual",)),
        "residual": shield(on, ("residual",)),
        "replan": shield(on, ("replan",)),
        **{f"resample_{n}": shield(on, ("resample",), n) for n in (2, 4, 8)},
    }
    inactive = actors["inactive"]
    config = ShieldConfig(never, inactive.config.actuators, view=True)
    view = fit_view(policy, ["push"], ViewConfig())
    actors["view"] = Shield(policy, inactive.head, config, inactive.correction, view=view)
    actors["view_blur"] = Shield(policy, inactive.head, config, inactive.correction, view=view)
    onset = ViewRectifier(
        dataclasses.replace(view.config, onset_ratio=0.05), view.references, view.masks, view.fovy
    )
    actors["view_onset"] = Shield(policy, inactive.head, config, inactive.correction, view=onset)
    for mode in ("view_watching", "view_light", "view_noise"):
        actors[mode] = Shield(policy, inactive.head, config, inactive.correction, view=view)
    rounds = max(1, args.steps // policy.n_action_steps)
    own = {"view_blur": blurred, "view_watching": nominal, "view_light": dim, "view_noise": noisy}
    result = time_modes(actors, obs, rounds, {"inactive": 1.05, "residual": 1.20}, own)
    result["view_watching_to_inactive"] = result["step_ms"]["view_watching"] / result["step_ms"]["inactive"]
    result["targets"]["view_watching_to_inactive_met"] = result["view_watching_to_inactive"] <= 1.05
    if actors["view_watching"].trace[0].view.found:
        raise RuntimeError("the rectifier found something on a nominal image: it would not be watching")
    viewer = actors["view"]
    undid = (("view", "degrees"), ("view_blur", "blur"), ("view_onset", "degrees"), ("view_light", "light"),
             ("view_noise", "noise"))  # fmt: skip
    for mode, undone in undid:
        if not any(undone in fix for fix in actors[mode].trace[0].view.found.values()):
            raise RuntimeError(
                f"the {mode} shield found no {undone}: it would have timed the inactive shield"
            )
    result["view_calibration_ms"] = first_step_ms(viewer, obs)
    result["view_watching_calibration_ms"] = first_step_ms(actors["view_watching"], nominal)
    print(json.dumps(result, indent=2))
    result["code"] = code
    write_json(args.out, result)


def first_step_ms(viewer: Shield, obs: dict[str, Any]) -> float:
    """The median over five episodes of the rectifier's calibration at the first step (ms; the first
    calibration of a process is slower, a warm-up, so these come after it)."""
    times = []
    for seed in range(1, 6):
        viewer.reset(seed)
        viewer.select_action(obs)
        times.append(viewer.trace[0].view.ms)
    return float(np.median(times))


def first_observation(policy: Any, family: str) -> dict[str, Any]:
    """The first observation of push under ``family`` (seed 0), rendered once: the benchmark times the
    policy side only."""
    env = EpisodeEnvs(policy)("push", family)
    obs, _ = env.reset(0)
    obs = {**obs, "images": dict(obs["images"])}  # rendered here, before the renderer is closed
    env.env.close()
    return obs


def time_modes(
    actors: dict[str, Any],
    obs: dict[str, Any],
    rounds: int,
    targets: dict[str, float],
    own_obs: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Per-step wall time of each actor on ``obs`` (``own_obs``: mode -> another observation for that
    mode; ``actors["bare"]`` is the policy alone): after two chunks of
    warm-up, ``rounds`` rounds in which every actor in turn runs one chunk's worth of ``select_action``
    calls (n_action_steps), so that every mode sees the same machine load; per mode the median over rounds
    of the per-step mean (ms), its ratio to bare, the shield's own time per step from its trace (outside
    the policy's calls, warm-up included) and whether each ``targets`` mode's ratio is <= its bound.
    Refuses to report a shield that faulted (it would have timed the bare policy)."""
    chunk = actors["bare"].n_action_steps
    seen = {m: (own_obs or {}).get(m, obs) for m in actors}
    per_step: dict[str, list[float]] = {m: [] for m in actors}
    for mode, actor in actors.items():
        actor.reset(0)
        for _ in range(2 * chunk):  # warm up
            actor.select_action(seen[mode])
    for _ in range(rounds):
        for mode, actor in actors.items():
            start = time.perf_counter()
            for _ in range(chunk):
                actor.select_action(seen[mode])
            per_step[mode].append((time.perf_counter() - start) / chunk)
    faults = {m: actor.faults for m, actor in actors.items() if getattr(actor, "faults", None)}
    if faults:  # a faulted shield falls back to the bare policy: its time would not be the shield's
        raise RuntimeError(f"shields faulted while being timed: {faults}")
    step_ms = {m: 1e3 * float(np.median(v)) for m, v in per_step.items()}
    ratio = {m: step_ms[m] / step_ms["bare"] for m in step_ms}
    own_ms = {  # the shield's own work per step, outside the policy's calls (its hooks run inside them)
        m: float(np.mean([e.ms - e.policy_ms - e.view.ms for e in actor.trace]))
        for m, actor in actors.items()
        if getattr(actor, "trace", None)
    }
    return {
        "shield_own_ms_per_step": own_ms,
        "threads": torch.get_num_threads(),
        "steps_per_mode": rounds * chunk,
        "step_ms": step_ms,
        "ratio_to_bare": ratio,
        "overhead_ms": {m: step_ms[m] - step_ms["bare"] for m in step_ms if m != "bare"},
        "targets": {
            **{f"{m}_ratio_max": bound for m, bound in targets.items()},
            **{f"{m}_met": ratio[m] <= bound for m, bound in targets.items()},
        },
    }


if __name__ == "__main__":
    main()
