"""The correction's value with an oracle trigger: restore a held-out episode at a chosen step and continue
once as it went and once with the correction injected, from the identical state.

Restore points (test split, read from the stored episodes): for a failed episode, the first step at which
the Phase 1 gate (its val-chosen setting over the calibrated risk of the stored activations) alarms, if
that is at or before t_f, and t_f - H; for a successful one, a step drawn at random (seeded). Failed
episodes are taken from ``families`` (action and joint noise by default: the action-expert-domain
failures a correction at an expert site can reach), successful ones from every family.

At a point the episode is **replayed** from its seed with the frozen policy (the replay's actions are
checked against the stored ones, so it is the same episode), the simulator, perturbation and policy
state are saved, and each branch continues from them to success or the horizon:

- ``bare`` needs no run: restored without injection, the branch is the stored episode (tested);
- ``<role>`` (``conceptor``, ``gaussian``, ``own_encoder``): for ``budget`` steps from the point, every
  new chunk is computed with delta = bound(U_k f(c)) added to the correction site at every token and
  denoising step; c is built from the last W steps of site records up to the step before (the latest a
  monitor has when the chunk is asked for), the flow's noise seeded by (seed, episode seed, step). The
  policy's own chunk noise is the bare branch's, so the branches differ by the correction only;
- ``expert``: the task's scripted expert from the same state (perturbations still on): the ceiling.

rescue rate = successes of a role's branch among failed episodes' points (the bare branch fails there);
harm rate = failures among successful episodes' points; both with Wilson 95% intervals, per role, and
rescue per failure type and family. Rows are saved after every point (``RUN/rescue_rows.json``); a rerun
with the same config and the same flows resumes.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlashield.config import config_to_dict
from vlashield.correction import rescues
from vlashield.correction.corrector import Corrector, open_corrector
from vlashield.correction.online import ResidualCorrection
from vlashield.correction.training import ROLES
from vlashield.io import ResumableRows
from vlashield.policies.base import SitePolicy
from vlashield.risk.gate import GateConfig, gate_trace
from vlashield.risk.model import RiskHead
from vlashield.risk.monitor import RiskMonitor
from vlashield.rollout.dataset import RolloutDataset

__all__ = ["RescueConfig", "rescue_points", "rescue_summary", "run_rescue"]

ROWS = "rescue_rows.json"


@dataclass
class RescueConfig:
    budget: int = 20  # control steps the correction stays on after the restore point
    roles: tuple[str, ...] = ROLES
    families: tuple[str, ...] = ("action_noise", "joint_noise")  # of the failed episodes restored
    max_failed: int | None = None  # failed episodes (None: every one of those families in the test split)
    max_successful: int | None = None
    seed: int = 0

    def validate(self) -> None:
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1 step, got {self.budget}")
        unknown = sorted(set(self.roles) - set(ROLES))
        if unknown:
            raise ValueError(f"unknown roles {unknown}; valid: {ROLES}")


def rescue_points(
    episodes: list[dict[str, Any]], p: list[np.ndarray], gate: GateConfig, horizon: int, cfg: RescueConfig
) -> list[dict[str, Any]]:
    """Restore points (module doc) for episodes with per-step calibrated risk ``p`` (T_e,) each."""
    rng = np.random.default_rng(cfg.seed)
    failed = [(e, r) for e, r in zip(episodes, p) if not e["success"] and e["family"] in cfg.families]
    successful = [(e, r) for e, r in zip(episodes, p) if e["success"]]
    failed, successful = failed[: cfg.max_failed], successful[: cfg.max_successful]
    points = []
    for e, risk in failed:
        active = gate_trace(risk, gate)
        first = int(np.argmax(active)) if active.any() else None
        if first is not None and first <= e["t_f"]:
            points.append({"episode": e, "point": "first_alarm", "step": first})
        points.append({"episode": e, "point": "t_f-H", "step": max(int(e["t_f"]) - horizon, 0)})
    for e, _ in successful:
        points.append(
            {"episode": e, "point": "random", "step": int(rng.integers(0, max(int(e["length"]) - 1, 1)))}
        )
    return points


class _Brancher:
    """Replays episodes and runs branches for one policy, risk head, corrector and set of flows."""

    def __init__(
        self,
        dataset: RolloutDataset,
        policy: SitePolicy,
        head: RiskHead,
        corrector: Corrector,
        run: Path,
        cfg,
    ):
        from vlashield.policies.scripted import ScriptedExpert
        from vlashield.rollout.episode import EpisodeEnvs

        self.dataset, self.policy, self.cfg = dataset, policy, cfg
        self.corrections = {
            role: ResidualCorrection(corrector, run / "corrector", role) for role in cfg.roles
        }
        self.site = corrector.site
        dtype = dataset.manifest["config"].get("activation_dtype", "float16")
        self.monitor = RiskMonitor(head, [corrector.site], dtype, policy.n_action_steps)
        tasks = next(iter(self.corrections.values())).tasks
        self.experts = {task: ScriptedExpert(task) for task in tasks}
        self.envs = EpisodeEnvs(policy)
        self._record: dict[str, np.ndarray] | None = None

    def _act(self, obs, delta: torch.Tensor | None) -> np.ndarray:
        """One step of the policy; the record of the chunk behind the action goes to the monitor."""
        with self.policy.read(self.monitor.sites) as capture:
            if delta is None:
                action = self.policy.select_action(obs)
            else:
                with self.policy.write(self.site, delta):
                    action = self.policy.select_action(obs)
        fresh = bool(capture.records)
        if fresh:
            latest = capture.latest()
            self._record = {s: latest[s][0].numpy() for s in self.monitor.sites}
        assert self._record is not None  # the first step computes a chunk
        self.monitor.push(self._record, fresh)
        return action

    def replay(self, e: dict[str, Any], step: int):
        """The episode up to ``step`` (exclusive); returns env, obs, the simulator, policy and monitor
        states."""
        from vlashield.rollout.replay import replay_stored

        env = self.envs(e["task"], e["variant"])
        self.policy.reset(int(e["seed"]))
        self.monitor.reset()
        stored = self.dataset.episode_steps(e, "action")
        obs = replay_stored(env, lambda o: self._act(o, None), e, stored, step)
        state = {
            "policy": self.policy.get_state(),
            "monitor": self.monitor.get_state(),
            "record": self._record,
        }
        return env, obs, env.snapshot(), state

    def branch(self, e, env, snapshot, state, role: str | None, step: int) -> bool:
        """Continue from the saved state: the expert (role None) or the policy with ``role``'s correction."""
        from vlashield.rollout.replay import continue_from

        obs = env.restore(snapshot)
        actor = self.experts[e["task"]] if role is None else None
        self.policy.set_state(state["policy"])
        self.monitor.set_state(state["monitor"])
        self._record = state["record"]
        if actor is not None:
            return continue_from(env, obs, actor.select_action)[0]

        def corrected(obs):
            t, delta = env.env.t, None
            if t < step + self.cfg.budget and self.policy.queued == 0 and self.monitor.reading is not None:
                delta = self.corrections[role].delta(
                    self.monitor.reading.z,
                    self.monitor.history(self.site),
                    e["task"],
                    (self.cfg.seed, int(e["seed"]), t),
                )
            return self._act(obs, delta)

        return continue_from(env, obs, corrected)[0]


def rescue_summary(rows: list[dict[str, Any]], roles: tuple[str, ...]) -> dict[str, Any]:
    """Phase 2's rescue test over its ``rows``: point counts and :func:`rescues.rescue_summary` by failure
    type, family and point."""
    failed = [r for r in rows if not r["bare_success"]]
    kept = [r for r in rows if r["bare_success"]]
    counts = {"failed_points": len(failed), "successful_points": len(kept)}
    return counts | rescues.rescue_summary(failed, kept, roles, ("failure_type", "family", "point"))


def run_rescue(
    dataset: RolloutDataset,
    run: str | Path,
    policy: SitePolicy,
    cfg: RescueConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The oracle-trigger rescue test on the test split (module doc); metrics under ``rescue``."""
    from vlashield.correction.phase2 import write_phase2_summary
    from vlashield.io import read_metrics, update_metrics
    from vlashield.risk.data import load_split
    from vlashield.risk.training import load_risk_head, predict
    from vlashield.rollout.collect import CHUNK_NOISE
    from vlashield.rollout.replay import use_replay_threads

    cfg = cfg or RescueConfig()
    cfg.validate()
    use_replay_threads()
    run = Path(run)
    if dataset.manifest.get("chunk_noise") != CHUNK_NOISE:
        raise ValueError(
            f"{dataset.path} was collected before the policy's chunk noise was keyed on (seed, step), so "
            "its episodes cannot be replayed from their seeds; collect it again"
        )
    corrector = open_corrector(dataset, run, policy)
    head = load_risk_head(run, dataset.manifest["policy_fingerprint"])
    setting = read_metrics(run, "gate_chosen_on_val", "vla-shield sweep-gate")["val"]
    if setting is None:
        raise ValueError(
            f"{run}: no gate setting was chosen on val, so there is no first alarm to restore at"
        )
    gate = GateConfig(setting["delta_high"], setting["delta_low"], setting["exit_steps"])
    test = load_split(dataset, "test")
    p = predict(head, test)["p"]
    points = rescue_points(
        test.episodes, [p[sl] for sl in test.episode_slices()], gate, head.config.horizon, cfg
    )
    path = run / ROWS
    # rows are reused only for the same config and the same flows (a retrained flow starts afresh)
    made_with = config_to_dict(cfg) | {
        "flows": {
            role: hashlib.sha256((run / "corrector" / f"flow_{role}.safetensors").read_bytes()).hexdigest()[
                :16
            ]
            for role in cfg.roles
        }
    }
    rows = ResumableRows(path, ("episode", "point"), made_with)
    brancher = _Brancher(dataset, policy, head, corrector, run, cfg)
    for i, pt in enumerate(points):
        e = pt["episode"]
        if (e["id"], pt["point"]) not in rows:
            env, _, snapshot, state = brancher.replay(e, pt["step"])
            row = {
                "episode": e["id"],
                "point": pt["point"],
                "step": pt["step"],
                "failure_type": e["failure_type"],
                "family": e["family"],
                "bare_success": bool(e["success"]),
                "expert": brancher.branch(e, env, snapshot, state, None, pt["step"]),
            }
            for role in cfg.roles:
                row[role] = brancher.branch(e, env, snapshot, state, role, pt["step"])
            rows.append(row)
        if progress is not None:
            progress(i + 1, len(points))
    summary = rescue_summary(rows.rows, cfg.roles) | {"config": config_to_dict(cfg), "gate": setting}
    flows = read_metrics(run, "flows", "vla-shield train-flow")
    for role in cfg.roles:
        flows[role] |= {
            "rescue_rate": summary[role]["rescue"]["rate"],
            "harm_rate": summary[role]["harm"]["rate"],
        }
    m = update_metrics(run, {"rescue": summary, "flows": flows})
    write_phase2_summary(run, m)
    return m
