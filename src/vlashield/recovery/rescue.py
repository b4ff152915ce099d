"""The oracle-trigger rescue test of corrections learned from recoveries, on held-out points.

The points are a recovery store of the **test** split (``collect_recovery`` with ``splits=("test",)``):
failing points of failed action- and joint-noise episodes and random points of successful ones, each
with the expert's success from it (the ceiling). At each point the episode is replayed from its seed
and, from the identical saved state, continued to success or the horizon once per arm:

- each correction (:class:`~vlashield.recovery.corrections.RecoveryCorrection`, named by its kind): for
  ``budget`` steps from the point, every new chunk is the correction's chunk;
- ``random``: the residual's chunk with its delta turned to a direction uniform on U_k's sphere (the
  same norm), drawn per chunk from (seed, episode seed, step);
- bare: the stored episode (a failing point's episode failed, a safe point's succeeded); expert: the
  store's ``expert_success``.

rescue = successes among failing points, harm = failures among safe points (Wilson 95%), and per
control the exact McNemar p of the correction against it on the failing points, by point and by episode
(:mod:`vlashield.correction.rescues`). Rows are saved after every point (``rows``), and a rerun with the
same arms and budget resumes.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from vlashield.correction import rescues
from vlashield.io import ResumableRows
from vlashield.policies.base import SitePolicy
from vlashield.recovery.corrections import RecoveryCorrection
from vlashield.recovery.data import RecoveryData, replay_points
from vlashield.rollout.dataset import RolloutDataset

__all__ = ["corrected_branch", "recovery_rescue", "rescue_summary"]


def corrected_branch(env, snapshot, state, policy: SitePolicy, point: dict, budget: int,
                     correction: RecoveryCorrection, random_seed: int | None = None,
                     before_chunk: Callable[[dict], None] | None = None) -> bool:  # fmt: skip
    """Continue from the saved state to success or the horizon, every new chunk of the ``budget`` steps
    from the point the correction's (the random control when ``random_seed`` is set); returns success.
    ``before_chunk(obs)`` runs before each corrected chunk but the first (a DAgger round records there,
    putting the simulator and the policy back)."""
    from vlashield.rollout.replay import continue_from

    obs = env.restore(snapshot)
    policy.set_state(state)
    step = int(point["step"])

    def act(o):
        t = env.env.t
        if t < step + budget and policy.queued == 0:
            if before_chunk is not None and t > step:
                before_chunk(o)
            key = None if random_seed is None else (random_seed, int(point["seed"]), t)
            policy.enqueue(correction.chunk(policy, o, point["task"], key)[0])
        return policy.select_action(o)

    return bool(continue_from(env, obs, act)[0])


def recovery_rescue(
    points: RecoveryData,
    dataset: RolloutDataset,
    policy: SitePolicy,
    corrections: dict[str, RecoveryCorrection],
    rows_path: str | Path,
    budget: int = 20,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run every arm at every point of ``points`` (module doc); returns the summary."""
    from vlashield.rollout.replay import use_replay_threads

    use_replay_threads()
    arms = [*corrections, *(["random"] if "residual" in corrections else [])]
    made_with = {"arms": arms, "budget": budget, "seed": seed, "points": points.path.name,
                 "corrections": {k: c.meta.get("figures") for k, c in corrections.items()}}  # fmt: skip
    rows = ResumableRows(rows_path, ("episode", "step"), made_with)
    todo: dict[str, dict[int, dict]] = {}
    for r in points.rows:
        if (r["episode"], r["step"]) not in rows:
            todo.setdefault(r["episode"], {})[int(r["step"])] = r

    def at(env, obs, p: dict, snapshot, state) -> None:
        row = {k: p[k] for k in ("episode", "task", "family", "failure_type", "step", "kind")}
        row |= {"bare": p["kind"] == "safe", "expert": p["expert_success"]}
        for arm in arms:
            correction = corrections["residual" if arm == "random" else arm]
            random_seed = seed if arm == "random" else None
            row[arm] = corrected_branch(env, snapshot, state, policy, p, budget, correction, random_seed)
        rows.append(row)
        if progress is not None:
            progress(len(rows.rows), len(points.rows))

    replay_points(dataset, policy, todo, at)
    return rescue_summary(rows.rows, arms)


def rescue_summary(rows: list[dict[str, Any]], arms: list[str]) -> dict[str, Any]:
    """The recovery rescue test over its ``rows``: point and episode counts and
    :func:`rescues.rescue_summary` by family and failure type, the random control compared with none."""
    failing = [r for r in rows if r["kind"] == "failing"]
    safe = [r for r in rows if r["kind"] == "safe"]
    counts = {"failing_points": len(failing), "safe_points": len(safe),
              "failing_episodes": len({r["episode"] for r in failing})}  # fmt: skip
    keys = ("family", "failure_type")
    return counts | rescues.rescue_summary(failing, safe, tuple(arms), keys, controls=("random",))
