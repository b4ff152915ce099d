"""Reading a collected rollout dataset: episodes across shards, step arrays, summary, splits by layout."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from vlashield.config import config_to_dict
from vlashield.io import write_json
from vlashield.rollout.collect import DATASET_SCHEMA, PRESETS, open_shards
from vlashield.rollout.store import StoreError

__all__ = ["RolloutDataset", "episode_id", "with_fresh_test"]

SPLITS = ("train", "val", "test")


def episode_id(row: dict[str, Any]) -> str:
    """The stable name of an episode: ``task|variant|seed``."""
    return f"{row['task']}|{row['variant']}|{row['seed']}"


T = TypeVar("T")


def _outcome_class(episodes: list[dict[str, Any]]) -> int:
    """A layout's outcome class: 0 no episode succeeded, 1 some did, 2 all did."""
    wins = sum(bool(e["success"]) for e in episodes)
    return 2 if wins == len(episodes) else int(wins > 0)


def _spread_by_class(items: list[T], classes: list[int]) -> list[T]:
    """``items`` reordered so that each class is spread evenly along the order: an item's key is its rank
    within its class plus a half, over the class's size (ties keep the given order; one class: as given)."""
    sizes, seen, keys = Counter(classes), Counter[int](), []
    for c in classes:
        keys.append((seen[c] + 0.5) / sizes[c])
        seen[c] += 1
    return [items[i] for i in sorted(range(len(items)), key=keys.__getitem__)]


class RolloutDataset:
    """A read-only view of ``DIR``: ``episodes`` (rows with ``shard`` and ``id``), ``steps(key)``."""

    def __init__(self, path: str | Path, verify: bool = False):
        self.path = Path(path)
        manifest_path = self.path / "dataset.json"
        if not manifest_path.exists():
            raise StoreError(f"{self.path} is not a rollout dataset (no dataset.json)")
        self.manifest = json.loads(manifest_path.read_text())
        if self.manifest.get("schema") != DATASET_SCHEMA:
            raise StoreError(
                f"{manifest_path} has schema {self.manifest.get('schema')!r}, expected {DATASET_SCHEMA!r}"
            )
        self.shards = open_shards(self.path)
        if verify:
            for shard in self.shards:
                shard.verify()
        # a fixed order (task, variant, seed), whichever worker's shard holds an episode: every reader of
        # the episodes (splits, restore points, branches) sees the same order for the same collection
        self.episodes = sorted(
            (
                {**row, "shard": i, "id": episode_id(row)}
                for i, shard in enumerate(self.shards)
                for row in shard.episodes
            ),
            key=lambda e: (e["task"], e["variant"], int(e["seed"])),
        )
        ids = [e["id"] for e in self.episodes]
        if len(ids) != len(set(ids)):
            dupes = [k for k, n in Counter(ids).items() if n > 1][:3]
            raise StoreError(f"{self.path}: episodes stored twice ({dupes})")

    @property
    def sites(self) -> dict[str, int]:
        return self.manifest["sites"]

    def provenance(self) -> dict[str, str]:
        """What a result file records about the data, the same on every machine: the collection preset
        (``custom`` for any other config) and, for a :func:`with_fresh_test` view, the name of the
        collection its test split comes from."""
        preset = next(
            (n for n, c in PRESETS.items() if config_to_dict(c) == self.manifest["config"]), "custom"
        )
        test_from = self.manifest.get("test_from")
        return {
            "dataset_preset": preset,
            "test_from": Path(test_from).name if test_from else "the collection's own test split",
        }

    def episode_steps(self, episode: dict[str, Any], key: str) -> np.ndarray:
        return self.shards[episode["shard"]].episode_steps(episode["episode_index"], key)

    def steps(self, key: str, episodes: list[dict[str, Any]] | None = None) -> np.ndarray:
        """One step array concatenated over ``episodes`` (default: all, in ``self.episodes`` order)."""
        chosen = self.episodes if episodes is None else episodes
        by_shard: dict[int, np.ndarray] = {}
        parts = []
        for e in chosen:
            if e["shard"] not in by_shard:
                by_shard[e["shard"]] = self.shards[e["shard"]].steps[key][:]
            parts.append(by_shard[e["shard"]][e["start"] : e["stop"]])
        return np.concatenate(parts) if parts else np.zeros((0,))

    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())

    def info(self) -> dict[str, Any]:
        """Episodes, steps, size, failure rate by variant and by task, label balance, failure types."""

        def rate(rows):
            return {"episodes": len(rows), "failure_rate": float(np.mean([not r["success"] for r in rows]))}

        by_variant, by_task = defaultdict(list), defaultdict(list)
        for e in self.episodes:
            by_variant[e["variant"]].append(e)
            by_task[e["task"]].append(e)
        y = self.steps("y") if self.episodes else np.zeros(0)
        steps = int(sum(e["length"] for e in self.episodes))
        activation_bytes = sum(
            arr.nbytes_stored() for s in self.shards for k, arr in s.steps.arrays() if k.startswith("act.")
        )
        return {
            "episodes": len(self.episodes),
            "steps": steps,
            "size_bytes": self.size_bytes(),
            "activation_bytes_per_step_per_site": activation_bytes / max(1, steps * len(self.sites)),
            "sites": self.sites,
            "policy_fingerprint": self.manifest["policy_fingerprint"],
            "failure_rate_by_variant": {k: rate(v) for k, v in sorted(by_variant.items())},
            "failure_rate_by_task": {k: rate(v) for k, v in sorted(by_task.items())},
            "failure_types": dict(Counter(e["failure_type"] for e in self.episodes if not e["success"])),
            "behaviours": dict(Counter(e["behaviour"] for e in self.episodes)),
            "label_balance": {
                "positive_steps": int(y.sum()),
                "fraction_positive": float(y.mean()) if len(y) else 0.0,
            },
            "splits": self.splits() is not None,
        }

    # ----------------------------------------------------------------------------------------- splits
    def split(
        self, fractions: tuple[float, float, float] = (0.7, 0.15, 0.15), seed: int = 0
    ) -> dict[str, list[str]]:
        """Train/val/test split by layout, stratified by task and outcome; saved to ``splits.json``.

        The unit is a layout, (task, seed): every episode of a layout (its nominal and perturbed runs,
        where a collection matches them) lands in one split, so no test layout was seen in training.
        Within a task, layouts are shuffled, then ordered so that each outcome class (every episode
        succeeded, none did, some did) is spread evenly along the order (a layout's key is its rank within
        its class over the class's size), and dealt to test, then val, until each holds its fraction of the
        task's episodes; the rest are train. So val and test each hold about their fraction of a task's
        successes and of its failures: Phase 1 chooses its gate on val's successes and failures, and a
        small collection whose shuffle put every success in train would leave it nothing to choose on."""
        if len(fractions) != 3 or any(f < 0 for f in fractions) or not np.isclose(sum(fractions), 1.0):
            raise ValueError(f"fractions must be three non-negative numbers summing to 1, got {fractions}")
        rng = np.random.default_rng(seed)
        layouts: dict[str, dict[int, list[dict]]] = defaultdict(lambda: defaultdict(list))
        for e in self.episodes:
            layouts[e["task"]][int(e["seed"])].append(e)
        out: dict[str, list[str]] = {name: [] for name in SPLITS}
        for task in sorted(layouts):
            groups = [layouts[task][s] for s in sorted(layouts[task])]
            shuffled = [groups[i] for i in rng.permutation(len(groups))]
            classes = [_outcome_class(g) for g in shuffled]
            total = sum(len(g) for g in groups)
            wanted = {"test": round(fractions[2] * total), "val": round(fractions[1] * total)}
            for group in _spread_by_class(shuffled, classes):
                name = next((k for k in ("test", "val") if wanted[k] > 0), "train")
                out[name] += sorted(e["id"] for e in group)
                if name != "train":
                    wanted[name] -= len(group)
        write_json(self.path / "splits.json", {"fractions": list(fractions), "seed": seed, **out})
        return out

    def splits(self) -> dict[str, list[str]] | None:
        path = self.path / "splits.json"
        if not path.exists():
            return None
        data = json.loads(path.read_text())
        return {name: data[name] for name in SPLITS}

    def split_episodes(self, name: str) -> list[dict[str, Any]]:
        splits = self.splits()
        if splits is None:
            raise StoreError(f"{self.path} has no splits yet: run `vla-shield dataset split {self.path}`")
        wanted = set(splits[name])
        return [e for e in self.episodes if e["id"] in wanted]


def with_fresh_test(base: RolloutDataset, fresh: RolloutDataset, out: str | Path) -> RolloutDataset:
    """A dataset at ``out`` whose train and val splits are ``base``'s and whose test split is every
    episode of ``fresh``, read through links to both datasets' shards (nothing is copied).

    For re-measuring on episodes nobody has looked at, after a method was changed with ``base``'s test
    figures seen. Refuses datasets of different policies or sites, a ``base`` without splits and a
    ``fresh`` that shares an episode with ``base``."""
    out = Path(out)
    if (
        base.manifest["policy_fingerprint"] != fresh.manifest["policy_fingerprint"]
        or base.sites != fresh.sites
    ):
        raise StoreError(f"{fresh.path} was collected with another policy or other sites than {base.path}")
    splits = base.splits()
    if splits is None:
        raise StoreError(f"{base.path} has no splits yet: run `vla-shield dataset split {base.path}`")
    shared = {e["id"] for e in base.episodes} & {e["id"] for e in fresh.episodes}
    if shared:
        raise StoreError(f"{fresh.path} shares {len(shared)} episodes with {base.path}, e.g. {min(shared)}")
    (out / "shards").mkdir(parents=True, exist_ok=True)
    for i, shard in enumerate([*base.shards, *fresh.shards]):
        link = out / "shards" / f"shard-{i:03d}"
        if not link.is_symlink():
            link.symlink_to(shard.path.resolve(), target_is_directory=True)
    manifest = base.manifest | {"test_from": str(fresh.path.resolve())}
    write_json(out / "dataset.json", manifest)
    test = [e["id"] for e in fresh.episodes]
    view = {"fractions": None, "seed": None, "train": splits["train"], "val": splits["val"], "test": test}
    write_json(out / "splits.json", view)
    return RolloutDataset(out)
