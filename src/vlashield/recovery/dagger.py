"""DAgger rounds for a correction learned from recoveries: the states only the corrected policy visits,
relabelled by the expert.

From every recoverable failing point (the expert succeeds from it) of a recovery store's train and val
splits, the episode is replayed from its
seed and continued with the correction on for ``budget`` steps (the rescue test's branch,
:func:`~vlashield.recovery.rescue.corrected_branch`); before each corrected chunk after the
first, the state is recorded as a new failing point exactly as :mod:`vlashield.recovery.data`
records one (the frozen policy's own chunk and site records there, the expert's next chunk, whether the
expert succeeds from it), with its ``origin`` (the source point's step) and ``round``. Training on the
union of the store and its rounds (``RecoveryData.union``) teaches the correction the states its own
actions lead to. The branch's success from each source point is kept too: the round's rescue rate on
training points. Stored like the recovery data (schema ``recovery``), appended per branch: a killed run
resumes.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.io import read_json, write_json
from vlashield.policies.base import SitePolicy
from vlashield.recovery.corrections import RecoveryCorrection
from vlashield.recovery.data import SCHEMA, Recorder, RecoveryData, point_row, replay_points
from vlashield.recovery.rescue import corrected_branch
from vlashield.rollout.dataset import RolloutDataset
from vlashield.rollout.store import EpisodeStore

__all__ = ["collect_dagger"]


def collect_dagger(
    source: RecoveryData,
    dataset: RolloutDataset,
    policy: SitePolicy,
    correction: RecoveryCorrection,
    out: str | Path,
    round_index: int,
    budget: int = 20,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Record round ``round_index`` into the store at ``out`` (module doc; resumes); returns the new
    points per split and the corrected branches' success from the source's failing points."""
    from vlashield.rollout.replay import use_replay_threads

    use_replay_threads()
    made_with = {"dagger_round": round_index, "budget": budget, "source": source.path.name,
                 "correction": correction.meta.get("figures"), "sites": list(source.sites),
                 "policy_fingerprint": policy.fingerprint()}  # fmt: skip
    store = EpisodeStore(out, SCHEMA, made_with)
    branches_path = Path(out) / "branches.json"
    outcomes: dict[str, bool] = read_json(branches_path) if branches_path.exists() else {}
    sources = [r for r in source.rows if r["kind"] == "failing" and r["split"] in ("train", "val")
               and r["expert_success"]]  # fmt: skip
    by_episode: dict[str, dict[int, dict]] = {}
    for r in sources:
        if f"{r['episode']}@{r['step']}" not in outcomes:
            by_episode.setdefault(r["episode"], {})[int(r["step"])] = r
    stored = {(r["episode"], r["origin"], r["step"]) for r in store.episodes}
    recorder, by_id = Recorder(policy, source.sites), {e["id"]: e for e in dataset.episodes}

    def at(env, obs, p: dict, snapshot, state) -> None:
        e, t = by_id[p["episode"]], int(p["step"])
        found: list[tuple[dict, dict]] = []

        def record(o: dict[str, Any]) -> None:
            here, mine = env.snapshot(), policy.get_state()
            arrays, rescued = recorder.record(env, o, e, "failing", here)
            env.restore(here)
            policy.set_state(mine)
            row = point_row(e, p["split"], env.env.t, "failing", rescued, o["instruction"])
            found.append((arrays, row | {"origin": t, "round": round_index}))

        success = corrected_branch(env, snapshot, state, policy, p, budget, correction, before_chunk=record)
        for arrays, row in found:  # the branch's points, then its outcome: a resumed branch is redone whole
            if (row["episode"], t, row["step"]) not in stored:
                store.append(arrays, row)
        outcomes[f"{p['episode']}@{t}"] = success
        write_json(branches_path, outcomes)
        if progress is not None:
            progress(len(outcomes), len(sources))

    replay_points(dataset, policy, by_episode, at)
    rows = store.episodes
    return {
        "round": round_index,
        "new_points": {s: sum(r["split"] == s for r in rows) for s in ("train", "val")},
        "expert_success_from_new": float(np.mean([bool(r["expert_success"]) for r in rows]))
        if rows else None,
        "branch_success": {
            s: float(np.mean([outcomes[f"{r['episode']}@{r['step']}"] for r in sources if r["split"] == s]))
            for s in ("train", "val") if any(r["split"] == s for r in sources)
        },
    }  # fmt: skip
