"""Paired closed-loop evaluation: the shielded policy against the same policy unshielded, pair by pair.

A *pair* is one (task, perturbation family, seed): both arms reset the environment and the policy from
the same seed, so they see the same layout, instruction and perturbation realisation, and the policy
draws the same chunk noise at the same step (keyed on (seed, step)); they differ only by what the shield
does. Each pair's run checks this (:func:`pairing_error`; an error otherwise): the perturbation's
realisation (``PerturbedEnv.realisation``: the seed, each perturbation's spec and the name that keys
its random stream, so every step's draw) must be the same in both arms, what the environment gave
(raw images and state, before the shield touched them) the same in both arms up to the first
step at which the actions handed to it differ, and those actions the same up to the first step at which
the shield changed the policy's input (a rectified image) or output (any step not taken by the bare
policy, and every step from a fault on: the policy then runs with what the shield left it, e.g. a chunk
flushed at a gate entry). Base arms are shared through a cache keyed on the labels, the variant's spec
and the policy's and code's fingerprints. A family is its continuous variant at the default strength; a
variant name (``image_blur/intermittent50``) can stand in for a family, with rows of its own; pair i of a
cell uses seed ``seed + i``.

Seeds: tuning (``tune-shield``) draws from the ``tune`` block of :mod:`vlashield.seeds`, evaluation from
the ``evaluate`` block, disjoint from each other and from every other block (training the policy,
checking the benchmark, tuning strengths, collecting data).

Per pair: both outcomes, whether the shield halted (a safe stop: not a success), its faults, the shield's
p_t and whether it acted at every step (``risk``, ``acted``: the report's gate traces), and per step
the base run's labels y_t (failure within H steps, counterfactual t_f as in collection) against whether
the shield *acted* at t (recovery mode: any step not taken by the bare policy). Per-step rates over the
steps both runs reached (docs/shield.md): FPR = acted & y=0 / y=0, TPR = acted & y=1 / y=1, precision =
acted & y=1 / acted; trigger rate = pairs with at least one gate entry / pairs.

Rows of ``OUT/closed_loop.json``, one per task x family and one per family over tasks (``task = "all"``):
``task, perturbation, n, shield_sr, base_sr, delta_sr, shield_ci95, base_ci95`` (Wilson),
``delta_ci95`` (Newcombe's paired score interval), ``rescues, harms, p_value`` (exact McNemar),
``trigger_rate, fpr, tpr, precision, halts, faults, policy_calls_per_step`` (chunk computations per
control step of the shield arm; N candidates count N), ``base_policy_calls_per_step``, ``ms_per_step``
(the shield arm's wall time per control step, policy included), ``routed`` (a routed shield's
entries per failure domain), ``rectified`` (pairs in which a view-rectifying shield restored a camera;
each pair keeps what it found, ``view``, and what it left out and why, ``view_abstained``) and
``fpr_any`` (the per-step FPR counting view-rectified steps as acting too; the pairing check counts them
as the shield acting).

Pairs are appended to ``OUT/pairs.jsonl`` as they finish (fsync'd; a torn last line is dropped), so a
killed run resumes where it stopped with identical results. Runs on the shared worker pool.
"""

from __future__ import annotations

import json
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlashield import seeds
from vlashield.config import config_to_dict
from vlashield.envs.perturbations import FAMILIES, VARIANTS, make_variant
from vlashield.envs.tasks import DEFAULT_TASKS
from vlashield.io import ResumableRows, atomic_write_text, write_json
from vlashield.policies.base import SitePolicy
from vlashield.rollout.episode import digest, same_observation
from vlashield.rollout.labels import LabelConfig
from vlashield.rollout.pool import map_on_workers
from vlashield.shield.artifact import load_shield, shield_id
from vlashield.shield.routing import DOMAINS
from vlashield.stages import code_fingerprint
from vlashield.stats import PairedOutcomes, wilson_interval

__all__ = [
    "ClosedLoopConfig",
    "closed_loop_markdown",
    "closed_loop_rows",
    "evaluate_shield",
    "pairs_row",
]

PAIRS = "pairs.jsonl"


@dataclass
class ClosedLoopConfig:
    policy: str = "pretrained"  # a load_policy spec
    tasks: tuple[str, ...] = DEFAULT_TASKS
    families: tuple[str, ...] = tuple(FAMILIES)  # families (their continuous variant) or variant names
    episodes: int = 20  # pairs per task and family
    seed: int = seeds.EVALUATE.first
    labels: LabelConfig = field(default_factory=LabelConfig)

    def validate(self) -> None:
        unknown = sorted(set(self.families) - set(FAMILIES) - set(VARIANTS))
        if unknown:
            raise ValueError(
                f"unknown families {unknown}; valid: {list(FAMILIES)} or variants {list(VARIANTS)}"
            )
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")

    def pairs(self) -> list[tuple[str, str, int]]:
        return [
            (task, family, self.seed + i)
            for task in self.tasks
            for family in self.families
            for i in range(self.episodes)
        ]


def _digest(actions: np.ndarray) -> list[str]:
    """Per-step digests of float32 actions: pairing is checked on these."""
    return [digest(a.astype(np.float32)) for a in actions]


def _first_difference(
    a: Sequence[str], b: Sequence[str], same: Callable[[str, str], bool] = operator.eq
) -> int:
    """The first step at which two digest sequences differ (``same`` is False); -1 when they agree (one
    ending early differs where it ends)."""
    common = min(len(a), len(b))
    differs = next((t for t in range(common) if not same(a[t], b[t])), None)
    return differs if differs is not None else (-1 if len(a) == len(b) else common)


def pairing_error(
    base: dict[str, Any], observations: list[str], actions: list[str], changed: int, realisation: dict
) -> tuple[int, str | None]:
    """The first step at which a shielded run's actions left its ``base`` arm's (-1: never), and why the
    two are not paired, or None: the perturbation's ``realisation`` (``PerturbedEnv.realisation``: what
    its draws at every step are a function of) must be the base arm's, the raw observations (digests)
    must agree up to and with that step, and the actions up to ``changed``, the first step at which the
    shield changed the policy's input or output."""
    diverged = _first_difference(actions, base["actions"])
    if realisation != base["realisation"]:
        return diverged, f"the arms' perturbations differ: {base['realisation']} vs {realisation}"
    seen = observations[: diverged + 1] if diverged != -1 else observations
    raw = _first_difference(seen, base["observations"][: len(seen)], same_observation)
    if raw != -1:
        return (
            diverged,
            f"the environment gave the arms other observations at step {raw} (another realisation?)",
        )
    if diverged != -1 and diverged < changed:
        return (
            diverged,
            f"the shielded run left the base run at step {diverged}, before the shield acted ({changed})",
        )
    return diverged, None


class PairWorker:
    """Runs both arms of pairs for one policy and shield (loaded once per worker, one torch thread)."""

    def __init__(self, policy: str, shield_dir: str, labels: dict[str, Any]):
        import cv2
        import torch

        from vlashield.config import config_from_dict
        from vlashield.policies.factory import load_policy
        from vlashield.rollout.episode import EpisodeEnvs
        from vlashield.shield.artifact import load_shield

        torch.set_num_threads(1)
        cv2.setNumThreads(1)  # the corruptions' and the rectifier's filters, one thread like torch
        self.policy = load_policy(policy)
        self.shield = load_shield(shield_dir, self.policy)
        self.labels = config_from_dict(LabelConfig, labels)
        self.envs = EpisodeEnvs(self.policy)
        self._replayers: dict[str, Any] = {}

    def base(self, task: str, family: str, seed: int) -> dict[str, Any]:
        """The unshielded arm with its labels."""
        from vlashield.envs.tasks import task_liftable
        from vlashield.rollout.episode import run_episode
        from vlashield.rollout.replay import label_trajectory, replayer_for

        env = self.envs(task, family)
        calls = []
        traj = run_episode(
            env,
            self.policy,
            seed,
            keep_snapshots=True,
            keep_digests=True,
            on_step=lambda *a: calls.append(self.policy.new_chunk),
        )
        if task not in self._replayers:
            self._replayers[task] = replayer_for(task)
        outcome, labels = label_trajectory(
            traj, self.labels, liftable=task_liftable(task), replayer=self._replayers[task]
        )
        return {
            "success": bool(traj.success),
            "length": traj.length,
            "failure_type": outcome.failure_type.value,
            "t_f": -1 if outcome.t_f is None else int(outcome.t_f),
            "y": "".join(str(int(v)) for v in labels["y"]),
            "actions": _digest(traj.actions),
            "observations": traj.observations,
            "realisation": env.realisation(),
            "policy_calls": int(sum(calls)),
        }

    def run(self, task: str, family: str, seed: int, base: dict[str, Any] | None = None) -> dict[str, Any]:
        from vlashield.rollout.episode import run_episode

        base = base or self.base(task, family, seed)
        shield = self.shield
        env = self.envs(task, family)
        traj = run_episode(env, shield, seed, keep_digests=True, stop=lambda: shield.halted)
        trace = shield.trace
        gated = np.array([e.acted for e in trace])
        rectified = np.array([e.rectified for e in trace])  # a view-rectifying shield's steps
        # from a fault on, the policy runs with whatever the shield left it (a chunk flushed at an entry)
        faulted = np.arange(len(trace)) >= (shield.faults[0]["t"] if shield.faults else len(trace))
        acted = gated | rectified | faulted  # any change of the policy's input or output
        entries = [e.t for e in trace if e.entered]
        digests = _digest(traj.actions)
        first_acted = int(np.argmax(acted)) if acted.any() else len(trace)
        assert traj.observations is not None  # kept: keep_digests
        diverged, error = pairing_error(base, traj.observations, digests, first_acted, env.realisation())
        if error is not None:
            raise RuntimeError(f"{task} {family} seed {seed}: the pair is not matched: {error}")
        common = min(len(digests), base["length"])
        y = np.array([int(c) for c in base["y"][:common]], dtype=bool)
        gated_seen, acted_seen = gated[:common], acted[:common]
        return {
            "task": task,
            "family": family,
            "seed": seed,
            "base": base,
            "shield_success": bool(traj.success),
            "halted": bool(shield.halted),
            "faults": [f["kind"] for f in shield.faults],
            "shield_length": traj.length,
            "entries": len(entries),
            "first_entry": entries[0] if entries else -1,
            "acted_steps": int(gated.sum()),
            "tp": int((gated_seen & y).sum()),
            "fp": int((gated_seen & ~y).sum()),
            "fp_any": int((acted_seen & ~y).sum()),  # counting view-rectified steps as acting too
            "rectified": bool(rectified.any()),
            "pos": int(y.sum()),
            "neg": int((~y).sum()),
            "policy_calls": int(sum(e.policy_calls for e in trace)),
            "diverged_at": diverged,
            "ms_per_step": float(np.mean([e.ms for e in trace])),
            "domains": [e.domain for e in trace if e.domain is not None],  # a routed shield's entries
            "risk": [None if e.p is None else round(float(e.p), 4) for e in trace],  # p_t per step
            "acted": "".join(str(int(v)) for v in gated),
            # what a view rectifier kept (per camera, at the step it was found) and what it left out, and why
            "view": [{"t": e.t, **e.view.found} for e in trace if e.view.found],
            "view_abstained": next((e.view.abstained for e in trace if e.view.abstained), {}),
        }


def _ratio(num: int, den: int) -> float | None:
    """num / den, or None (JSON null) when nothing was counted."""
    return num / den if den else None


def pairs_row(task: str, family: str, pairs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row of closed_loop.json (module doc) over ``pairs``, labelled ``task`` and ``family``."""
    n = len(pairs)
    base = [p["base"]["success"] for p in pairs]
    shield = [p["shield_success"] for p in pairs]
    paired = PairedOutcomes.of(zip(base, shield))
    tp, fp = sum(p["tp"] for p in pairs), sum(p["fp"] for p in pairs)
    steps = sum(p["shield_length"] for p in pairs)
    return {
        "task": task,
        "perturbation": family,
        "n": n,
        "shield_sr": paired.treated_sr,
        "base_sr": paired.base_sr,
        "delta_sr": paired.delta,
        "shield_ci95": list(wilson_interval(sum(shield), n)),
        "base_ci95": list(wilson_interval(sum(base), n)),
        "delta_ci95": paired.delta_ci95(),
        "rescues": paired.rescues,
        "harms": paired.harms,
        "p_value": paired.p_value(),
        "trigger_rate": sum(p["entries"] > 0 for p in pairs) / n,
        "fpr": _ratio(fp, sum(p["neg"] for p in pairs)),
        "tpr": _ratio(tp, sum(p["pos"] for p in pairs)),
        "precision": _ratio(tp, tp + fp),
        "halts": sum(p["halted"] for p in pairs),
        "faults": sum(len(p["faults"]) for p in pairs),
        "policy_calls_per_step": _ratio(sum(p["policy_calls"] for p in pairs), steps),
        "base_policy_calls_per_step": _ratio(
            sum(p["base"]["policy_calls"] for p in pairs), sum(p["base"]["length"] for p in pairs)
        ),
        "ms_per_step": _ratio(sum(p["ms_per_step"] * p["shield_length"] for p in pairs), steps)
        if all("ms_per_step" in p for p in pairs)
        else None,
        "routed": {d: sum(p.get("domains", []).count(d) for p in pairs) for d in DOMAINS},
        "rectified": sum(p.get("rectified", False) for p in pairs),
        "fpr_any": _ratio(sum(p.get("fp_any", p["fp"]) for p in pairs), sum(p["neg"] for p in pairs)),
    }


def closed_loop_rows(pairs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows of closed_loop.json (module doc): per task x family, then per family over tasks (families,
    then named variants, in the benchmark's order)."""
    pairs = sorted(pairs, key=lambda p: (p["task"], p["family"], p["seed"]))
    tasks = list(dict.fromkeys(p["task"] for p in pairs))
    families = [f for f in dict.fromkeys((*FAMILIES, *VARIANTS)) if any(p["family"] == f for p in pairs)]
    rows = [
        pairs_row(t, f, cell)
        for t in tasks
        for f in families
        if (cell := [p for p in pairs if p["task"] == t and p["family"] == f])
    ]
    rows += [pairs_row("all", f, [p for p in pairs if p["family"] == f]) for f in families]
    return rows


def pair_outcomes(pairs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One compact row per pair, for a results file to keep the pairs behind its figures: task, family,
    seed, each arm's success and length, whether the view rectifier acted and what it kept."""
    return [
        {"task": p["task"], "family": p["family"], "seed": p["seed"], "base": p["base"]["success"],
         "shield": p["shield_success"], "base_length": p["base"]["length"],
         "shield_length": p["shield_length"], "rectified": p.get("rectified", False),
         "view": p.get("view", [])}
        for p in sorted(pairs, key=lambda p: (p["task"], p["family"], p["seed"]))
    ]  # fmt: skip


def _pct(r: dict[str, Any], key: str) -> str:
    lo, hi = r[key.replace("_sr", "_ci95")]
    return (
        f"{r[key]:+.2f} [{lo:+.2f}, {hi:+.2f}]" if key == "delta_sr" else f"{r[key]:.2f} [{lo:.2f}, {hi:.2f}]"
    )


def _num(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def closed_loop_markdown(
    rows: list[dict[str, Any]], title: str = "Closed loop: shield vs matched base"
) -> str:
    """Tables 6/7-style Markdown of closed_loop.json's rows."""
    head = (
        "| task | perturbation | n | shield SR | base SR | Delta SR | rescues / harms | McNemar p | "
        "trigger | FPR | TPR | precision | halts | calls/step |\n|" + "---|" * 14 + "\n"
    )
    body = "".join(
        f"| {r['task']} | {r['perturbation']} | {r['n']} | {_pct(r, 'shield_sr')} | {_pct(r, 'base_sr')} | "
        f"{_pct(r, 'delta_sr')} | {r['rescues']} / {r['harms']} | {r['p_value']:.3f} | "
        f"{r['trigger_rate']:.2f} | {_num(r['fpr'])} | {_num(r['tpr'])} | {_num(r['precision'])} | "
        f"{r['halts']} | {_num(r['policy_calls_per_step'], 2)} "
        f"({_num(r['base_policy_calls_per_step'], 2)}) |\n"
        for r in rows
    )
    note = (
        "\nSR with Wilson 95% intervals; Delta SR with Newcombe's paired interval; McNemar exact over the "
        "discordant pairs; FPR / TPR / precision per step against the base run's labels; calls/step: "
        "chunk computations per control step, shield (base).\n"
    )
    return f"## {title}\n\n{head}{body}{note}"


def _base_provenance(cfg: ClosedLoopConfig, policy: SitePolicy) -> Callable[[str, str], dict[str, Any]]:
    """``made(task, family)``: what a cached base arm of that cell was made with (the labels, the
    variant's spec at the task's strength, the policy's and the code's fingerprints)."""
    common = {
        "labels": config_to_dict(cfg.labels),
        "policy": cfg.policy,
        "policy_fingerprint": policy.fingerprint(),
        "code": code_fingerprint(),
    }

    def made(task: str, family: str) -> dict[str, Any]:
        variant = make_variant(family, None, task)
        return common | {"variant": {"family": variant.family, **config_to_dict(variant)}}

    return made


def evaluate_shield(
    shield_dir: str | Path,
    cfg: ClosedLoopConfig,
    out: str | Path,
    *,
    workers: int = 2,
    ray_address: str | None = None,
    base_cache: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run every pair of ``cfg`` not yet in ``OUT/pairs.jsonl`` and write closed_loop.json / .md.
    ``base_cache`` (a JSON-lines file) shares base arms between shields evaluated on the same seeds."""
    from vlashield.policies.factory import load_policy

    cfg.validate()
    shield_dir, out = Path(shield_dir), Path(out)
    shield = load_shield(shield_dir, load_policy(cfg.policy))  # a wrong folder or policy fails here
    if shield.config.actuators.uses("handover"):
        from vlashield.policies.scripted import has_scripted_expert

        if missing := [t for t in cfg.tasks if not has_scripted_expert(t)]:
            raise ValueError(f"the shield hands over to a scripted expert, which tasks {missing} do not have")
    if shield.view is not None and (missing := [t for t in cfg.tasks if t not in shield.view.tasks]):
        raise ValueError(f"the shield's view rectifier has no reference for tasks {missing}")
    out.mkdir(parents=True, exist_ok=True)
    made_with = {"config": config_to_dict(cfg), "shield": shield_id(shield_dir)}
    config_path = out / "closed_loop.config.json"
    if config_path.exists():
        if json.loads(config_path.read_text()) != made_with:
            raise ValueError(f"{out} holds an evaluation of another shield or config; use a new folder")
    else:
        write_json(config_path, made_with)
    pairs = ResumableRows(out / PAIRS, ("task", "family", "seed"))
    cache = ResumableRows(base_cache, ("task", "family", "seed")) if base_cache is not None else None
    made = _base_provenance(cfg, shield.policy)
    cached = {
        pairs.key_of(b): b["base"]  # the cache's rows have the pairs' key fields
        for b in (cache.rows if cache is not None else [])
        if b.get("made") == made(b["task"], b["family"])
    }
    todo = [(t, f, s, cached.get((t, f, s))) for t, f, s in cfg.pairs() if (t, f, s) not in pairs]
    for pair in map_on_workers(
        PairWorker,
        lambda i: (cfg.policy, str(shield_dir), config_to_dict(cfg.labels)),
        todo,
        workers=workers,
        ray_address=ray_address,
        progress=progress,
    ):
        pairs.append(pair)
        key = pairs.key_of(pair)
        if cache is not None and key not in cached:
            cache.append(dict(zip(cache.key, key)) | {"made": made(*key[:2]), "base": pair["base"]})
    rows = closed_loop_rows(pairs.rows)
    report = {"config": config_to_dict(cfg), "shield": made_with["shield"], "rows": rows}
    write_json(out / "closed_loop.json", report)
    atomic_write_text(out / "closed_loop.md", closed_loop_markdown(rows))
    return report
