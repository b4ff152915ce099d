"""Counterfactual branches: the value of intervening at a state, measured by continuing from it twice.

At sampled steps t of collected episodes (``split``, default val) the episode is **replayed** from its seed
behind a shield that never acts (its actions are checked against the stored ones, so it is the same
episode), and the simulator, perturbation, policy and shield state before step t are saved. From that
state one branch per *arm* runs to success, the horizon or a safe stop:

- ``bare``: nothing engaged. It must reproduce the stored episode from t on, action for action, and its
  outcome (checked; an error otherwise): the restore is exact, so every other arm differs by the
  intervention only (same perturbation realisation, same chunk noise at the same step);
- ``<actuator>`` (residual, replan, resample, retry, halt, handover; :mod:`vlashield.shield.actuators`):
  the shield's actuator engaged at t, as a gate entry after step t-1 would engage it, through a
  :class:`~vlashield.shield.gate.ForcedGate`; a remedy stays on for ``budget`` steps, a retry runs its
  back-off once, halt and handover hold to the end. Each arm has the shield folder's actuator settings.

The *value of intervention* of an arm at a state is success(arm) - success(bare), in {-1, 0, +1}; with the
time to outcome (steps from t to success or to the end) it is what a learned gate learns from. Every branch
also records the gate's inputs at the state (:func:`vlashield.shield.features.state_features`, columns
``f.<name>``) and the stored label y_t (failure within H steps: a trigger at y = 0 is a false trigger).

Points: ``states`` distinct steps per episode (seeded by ``seed`` and the episode seed), for episodes of
``families`` (``max_episodes``: the first of a seeded shuffle), drawn by ``points``:

- ``uniform``: from 1..length-1 of every episode (a gate's false triggers are judged on these);
- ``near_failure``: from t_f - ``window``..t_f of the *failed* episodes only, where a gate that reads
  rising risk is asked (uniform states fall mostly in episodes that succeed anyway). Meant to be pooled
  with a uniform run's branches: ``fit-value-gate`` takes several folders per split.

Storage (schema ``vlashield.branches``): ``OUT/branches.json`` (config, shield id, policy fingerprint,
dataset provenance) and one :class:`~vlashield.rollout.store.EpisodeStore` shard per worker,
``OUT/shards/shard-<i>/``: a row per branch (episode, step, arm, outcome, features) with its steps
(``action`` (T, A) float32, ``p`` (T,) float32, NaN where the shield read no risk, ``acted`` (T,) bool).
A killed run resumes: committed branches are kept, the rest of a point is redone. Runs on the shared
worker pool (Ray).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_from_dict, config_to_dict
from vlashield.envs.perturbations import FAMILIES
from vlashield.io import atomic_write_text, write_json
from vlashield.rollout.pool import map_on_workers
from vlashield.rollout.store import EpisodeStore, read_json
from vlashield.shield.actuators import ACTUATORS, COMBINABLE
from vlashield.shield.artifact import shield_id
from vlashield.stats import PairedOutcomes, wilson_interval

__all__ = [
    "BranchConfig",
    "branch_manifest",
    "branch_markdown",
    "branch_points",
    "branch_sets",
    "branch_summary",
    "read_branches",
    "run_branches",
]

SCHEMA = "vlashield.branches"
SHARD_SCHEMA = "vlashield.branches.shard"
BARE = "bare"
POINTS = ("uniform", "near_failure")


@dataclass
class BranchConfig:
    split: str = "val"
    actuators: tuple[str, ...] = ("residual", "resample", "retry", "handover")  # arms besides bare
    states: int = 4  # restore points per episode
    budget: int = 20  # control steps a remedy stays engaged
    families: tuple[str, ...] = tuple(FAMILIES)
    max_episodes: int | None = None
    seed: int = 0
    points: str = "uniform"  # or "near_failure" (module doc)
    window: int = 60  # near_failure: steps before t_f to draw from (2 H at the default horizon)

    def validate(self) -> None:
        unknown = sorted(set(self.actuators) - set(ACTUATORS))
        if unknown or not self.actuators:
            raise ValueError(f"unknown or no actuators {unknown}; valid: {list(ACTUATORS)}")
        bad = sorted(set(self.families) - set(FAMILIES))
        if bad:
            raise ValueError(f"unknown families {bad}; valid: {list(FAMILIES)}")
        if self.states < 1 or self.budget < 1:
            raise ValueError("states and budget must be >= 1")
        if self.split not in ("train", "val", "test"):
            raise ValueError(f"split must be train, val or test, got {self.split!r}")
        if self.points not in POINTS or self.window < 1:
            raise ValueError(
                f"points must be one of {POINTS} and window >= 1, got {self.points!r}, {self.window}"
            )

    @property
    def arms(self) -> tuple[str, ...]:
        return (BARE, *self.actuators)


def branch_points(episodes: list[dict[str, Any]], cfg: BranchConfig) -> list[tuple[dict[str, Any], int]]:
    """(episode row, step) restore points (module doc), in a fixed order."""
    chosen = [e for e in episodes if e["family"] in cfg.families and int(e["length"]) >= 2]
    if cfg.points == "near_failure":
        chosen = [e for e in chosen if not e["success"] and int(e["t_f"]) >= 1]
    order = np.random.default_rng(cfg.seed).permutation(len(chosen))
    chosen = [chosen[i] for i in order][: cfg.max_episodes]
    points = []
    for e in chosen:
        rng = np.random.default_rng([cfg.seed, int(e["seed"])])
        last = int(e["length"]) - 1
        if cfg.points == "near_failure":
            t_f = min(int(e["t_f"]), last)
            steps = np.arange(max(1, t_f - cfg.window), t_f + 1)
        else:
            steps = np.arange(1, last + 1)
        picked = rng.choice(steps, size=min(cfg.states, len(steps)), replace=False)
        points += [(e, int(t)) for t in sorted(picked)]
    return points


def _engaged_steps(arm: str, budget: int) -> int | None:
    return budget if arm in COMBINABLE or arm == "retry" else None


class BranchWorker:
    """Replays episodes and runs every arm of a point for one dataset and shield; writes one shard."""

    def __init__(
        self, data: str, shield_dir: str, cfg: dict[str, Any], made_with: dict[str, Any], shard: str
    ):
        import torch

        from vlashield.policies.factory import load_policy
        from vlashield.rollout.dataset import RolloutDataset
        from vlashield.rollout.episode import EpisodeEnvs
        from vlashield.shield.artifact import load_shield
        from vlashield.shield.gate import ForcedGate
        from vlashield.shield.shield import Shield

        torch.set_num_threads(1)
        self.cfg = config_from_dict(BranchConfig, cfg)
        self.dataset = RolloutDataset(data)
        self.policy = load_policy(self.dataset.manifest["config"]["policy"])
        base = load_shield(shield_dir, self.policy)
        self.shields = {}
        for arm in self.cfg.arms:
            actuators = base.config.actuators.actuators if arm == BARE else (arm,)
            config = dataclasses.replace(
                base.config, actuators=dataclasses.replace(base.config.actuators, actuators=actuators)
            )
            self.shields[arm] = Shield(self.policy, base.head, config, base.correction, gate=ForcedGate())
        self.envs = EpisodeEnvs(self.policy)
        self.store = EpisodeStore(shard, SHARD_SCHEMA, made_with)

    def run(self, e: dict[str, Any], step: int, arms: list[str]) -> list[dict[str, Any]]:
        """Replay episode ``e`` to ``step``, branch every arm of ``arms`` from there, commit each."""
        from vlashield.rollout.replay import REPLAY_ATOL, continue_from, replay_stored
        from vlashield.shield.features import state_features

        replay = self.shields[BARE]
        env = self.envs(e["task"], e["variant"])
        replay.reset(int(e["seed"]))
        stored = self.dataset.episode_steps(e, "action")
        labels = self.dataset.episode_steps(e, "y")
        obs = replay_stored(env, replay.select_action, e, stored, step)
        snapshot, state = env.snapshot(), replay.get_state()
        features = state_features(replay, obs, replay.config.actuators.num_samples)
        rows = []
        for arm in arms:
            shield = self.shields[arm]
            obs = env.restore(snapshot)
            shield.set_state(state)
            if arm != BARE:
                shield.engage(obs, _engaged_steps(arm, self.cfg.budget))
            stop = functools.partial(getattr, shield, "halted")  # a halt ends the branch as a safe stop
            success, taken = continue_from(env, obs, shield.select_action, stop=stop)
            actions = [a.astype(np.float32) for a in taken]
            trace = shield.trace[step:]
            same = len(actions) == len(stored) - step and np.allclose(
                actions, stored[step:], atol=REPLAY_ATOL
            )
            if arm == BARE and (success != bool(e["success"]) or not same):
                raise RuntimeError(
                    f"the bare branch of {e['id']} at step {step} does not reproduce the stored episode: "
                    "the restored state is not the state the episode was in"
                )
            row = {
                "episode": e["id"],
                "task": e["task"],
                "variant": e["variant"],
                "family": e["family"],
                "seed": int(e["seed"]),
                "step": step,
                "arm": arm,
                "success": success,
                "steps_to_outcome": len(actions),
                "halted": bool(shield.halted),
                "faults": len(shield.faults),
                "policy_calls": int(sum(s.policy_calls for s in trace)),
                "stored_success": bool(e["success"]),
                "stored_failure_type": e["failure_type"],
                "t_f": int(e["t_f"]),
                "y": bool(labels[step]),  # the stored label at the state: failure within H steps
            } | {f"f.{k}": float(v) for k, v in features.items()}
            steps = {
                "action": np.stack(actions) if actions else np.zeros((0, stored.shape[1]), np.float32),
                "p": np.array([np.nan if s.p is None else s.p for s in trace], dtype=np.float32),
                "acted": np.array([s.acted for s in trace], dtype=bool),
            }
            self.store.append(steps, row)
            rows.append(row)
        return rows


def read_branches(out: str | Path) -> list[dict[str, Any]]:
    """Every committed branch row of ``OUT`` (shards in name order)."""
    return [
        row
        for path in sorted((Path(out) / "shards").glob("shard-*"))
        for row in EpisodeStore(path, SHARD_SCHEMA, readonly=True).episodes
    ]


def _value(pairs: list[tuple[bool, bool]]) -> dict[str, Any]:
    """Value of intervention over (bare success, arm success) pairs: mean, paired interval, counts."""
    paired = PairedOutcomes.of(pairs)
    n, rescues, harms = paired.n, paired.rescues, paired.harms
    failing = rescues + paired.neither
    return {
        "n": n,
        "bare_sr": paired.base_sr,
        "arm_sr": paired.treated_sr,
        "value": paired.delta,
        "value_ci95": paired.delta_ci95(),
        "rescues": rescues,
        "harms": harms,
        "p_value": paired.p_value(),
        "rescue_rate": rescues / failing if failing else None,
        "rescue_ci95": list(wilson_interval(rescues, failing)),
        "harm_rate": harms / (n - failing) if n > failing else None,
        "harm_ci95": list(wilson_interval(harms, n - failing)),
    }


def branch_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Value of intervention per arm, over all points and per family (points with a bare branch only)."""
    bare = {(r["episode"], r["step"]): r["success"] for r in rows if r["arm"] == BARE}
    arms = list(dict.fromkeys(r["arm"] for r in rows if r["arm"] != BARE))
    families = [f for f in FAMILIES if any(r["family"] == f for r in rows)]
    out: dict[str, Any] = {"points": len(bare), "arms": {}}
    for arm in arms:
        mine = [r for r in rows if r["arm"] == arm and (r["episode"], r["step"]) in bare]
        if not mine:
            continue
        pairs = {
            f: [(bare[(r["episode"], r["step"])], r["success"]) for r in mine if r["family"] == f]
            for f in families
        }
        out["arms"][arm] = {
            "all": _value([p for ps in pairs.values() for p in ps]),
            "families": {f: _value(ps) for f, ps in pairs.items() if ps},
        }
    return out


def branch_markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table: one row per arm and family."""
    lines = [
        "## Counterfactual branches: the value of intervening (arm - bare, same state)\n",
        "| arm | family | points | bare SR | arm SR | value [95%] | rescues / harms | McNemar p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for arm, entry in summary["arms"].items():
        for family, v in [("all", entry["all"]), *entry["families"].items()]:
            lo, hi = v["value_ci95"]
            lines.append(
                f"| {arm} | {family} | {v['n']} | {v['bare_sr']:.2f} | {v['arm_sr']:.2f} | "
                f"{v['value']:+.3f} [{lo:+.3f}, {hi:+.3f}] | {v['rescues']} / {v['harms']} | "
                f"{v['p_value']:.3f} |"
            )
    note = (
        "\nvalue: mean of success(arm) - success(bare) over points, Newcombe's paired interval; exact "
        "McNemar over the discordant points.\n"
    )
    return "\n".join(lines) + "\n" + note


def branch_manifest(out: str | Path) -> dict[str, Any]:
    """``OUT/branches.json``: the config, shield id, policy fingerprint, data provenance."""
    path = Path(out) / "branches.json"
    if not path.exists():
        raise FileNotFoundError(f"{out} holds no branches (branches.json missing)")
    return read_json(path)


def _manifest(out: Path, made_with: dict[str, Any]) -> None:
    path = out / "branches.json"
    if path.exists():
        if branch_manifest(out) != made_with:
            raise ValueError(f"{out} holds branches of another shield, dataset or config; use a new folder")
        return
    out.mkdir(parents=True, exist_ok=True)
    write_json(path, made_with)


def run_branches(
    data: str | Path,
    shield_dir: str | Path,
    cfg: BranchConfig,
    out: str | Path,
    *,
    workers: int = 2,
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run every branch of ``cfg`` not yet in ``OUT`` (module doc); writes and returns the summary."""
    from vlashield.policies.factory import load_policy
    from vlashield.policies.scripted import has_scripted_expert
    from vlashield.rollout.collect import CHUNK_NOISE
    from vlashield.rollout.dataset import RolloutDataset
    from vlashield.shield.artifact import load_shield

    cfg.validate()
    out, shield_dir = Path(out), Path(shield_dir)
    dataset = RolloutDataset(data)
    if dataset.manifest.get("chunk_noise") != CHUNK_NOISE:
        raise ValueError(
            f"{data} was collected before chunk noise was keyed on (seed, step): it cannot replay"
        )
    policy = load_policy(dataset.manifest["config"]["policy"])
    shield = load_shield(shield_dir, policy)  # another policy's shield is refused here, by name
    if "residual" in cfg.actuators and shield.correction is None:
        raise ValueError(f"the residual arm needs a shield with a corrector; {shield_dir} has none")
    episodes = dataset.split_episodes(cfg.split)
    tasks = {e["task"] for e in episodes}
    if "handover" in cfg.actuators and (missing := sorted(t for t in tasks if not has_scripted_expert(t))):
        raise ValueError(f"the handover arm needs a scripted expert, which tasks {missing} do not have")
    made_with = {
        "schema": SCHEMA,
        "version": 1,
        "config": config_to_dict(cfg),
        "shield": shield_id(shield_dir),
        "policy_fingerprint": policy.fingerprint(),
        "data": dataset.provenance(),
    }
    _manifest(out, made_with)
    done = {(r["episode"], r["step"], r["arm"]) for r in read_branches(out)}
    jobs = []
    for e, step in branch_points(episodes, cfg):
        arms = [a for a in cfg.arms if (e["id"], step, a) not in done]
        if arms:
            jobs.append((e, step, arms))
    for _ in map_on_workers(
        BranchWorker,
        lambda i: (
            str(data),
            str(shield_dir),
            config_to_dict(cfg),
            made_with,
            str(out / "shards" / f"shard-{i:03d}"),
        ),
        jobs,
        workers=workers,
        ray_address=ray_address,
        progress=progress,
    ):
        pass
    summary = branch_summary(read_branches(out)) | {
        "config": config_to_dict(cfg),
        "shield": made_with["shield"],
    }
    write_json(out / "branch_summary.json", summary)
    atomic_write_text(out / "branch_summary.md", branch_markdown(summary))
    return summary


def branch_sets(
    sets: list[str | Path | list[str | Path]], shield_dir: str | Path
) -> tuple[list[list[dict[str, Any]]], int]:
    """The branch rows of each set of folders in ``sets`` (a folder or a list of folders each, e.g. a
    uniform and a near-failure run), checked to be made with the shield in ``shield_dir`` and one
    remedy budget; returns the rows per set and that budget."""
    folders = [[f] if isinstance(f, str | Path) else list(f) for f in sets]
    made = [branch_manifest(folder) for group in folders for folder in group]
    if any(m["shield"] != shield_id(Path(shield_dir)) for m in made):
        raise ValueError(f"the branches were made with another shield than {shield_dir}")
    budgets = {m["config"]["budget"] for m in made}
    if len(budgets) > 1:
        raise ValueError(f"the branches were made with different remedy budgets {sorted(budgets)}")
    return [[row for folder in group for row in read_branches(folder)] for group in folders], budgets.pop()
