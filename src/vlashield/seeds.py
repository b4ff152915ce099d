"""Every block of episode seeds the project uses, named, so that no two jobs share an episode.

An episode's seed fixes its layout, instruction, perturbation realisation and the policy's chunk noise,
so a seed used to train, tune or choose something must never reappear where a result is measured. Each
job below takes its first seed from its block here (tested: no two blocks overlap, and no module writes
a seed of its own). A block is ``size`` seeds from ``first``; a block with ``repeats`` > 1 is that many
such runs, ``stride`` apart (demonstrations: one run per task).

**Samples.** A measurement that needs seeds no other measurement used (a benchmark's fresh held-out
block, a probe's) takes a *sample*: a named stretch of one block, of that block's role (:data:`SAMPLES`;
tested: each lies inside a block of its role and no two overlap, so a benchmark's seeds are never
written as an offset of a block).

**Layout roles.** Where a benchmark has a fixed pool of layouts (LIBERO: 50 init states per task), a
seed picks one, and a policy evaluated on layouts it was trained on succeeds by memory. Each block has a
role, and a seed reaches only the layouts of its block's role (:func:`layout_of`): ``train`` (demonstrations,
training collections, reference images) the first 60% of the pool, ``tune`` (tuning, probes, strengths,
checks) the next 20%, ``evaluate`` the last 20% (LIBERO: 0-29, 30-39, 40-49). A seed outside every block
is a ``train`` seed, so an evaluation layout is reached only from an evaluation block (tested).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BLOCKS",
    "CHECK",
    "COLLECT",
    "COLLECT_EVAL",
    "COLLECT_RECOVERY",
    "COLLECT_SMOKE",
    "COLLECT_SPEED",
    "COLLECT_VISION",
    "DEMOS",
    "EVALUATE",
    "LAYOUT_ROLES",
    "POLICY_EVAL",
    "POLICY_TUNE",
    "SAMPLES",
    "STRENGTHS",
    "TUNE",
    "VIEW_FIT",
    "VIEW_PROBE",
    "SeedBlock",
    "block_of",
    "evaluation_leaks",
    "layout_of",
    "layout_roles",
    "misplaced_samples",
    "overlapping",
]

LAYOUT_ROLES = ("train", "tune", "evaluate")  # in the order they take their share of a layout pool
_LAYOUT_SHARES = (0.6, 0.2, 0.2)


@dataclass(frozen=True)
class SeedBlock:
    """``repeats`` runs of ``size`` seeds, the k-th from ``first + k * stride``."""

    name: str
    first: int
    size: int
    what: str
    role: str  # which layouts its seeds reach (module doc): train | tune | evaluate
    stride: int = 0
    repeats: int = 1

    def __post_init__(self) -> None:
        if self.role not in LAYOUT_ROLES:
            raise ValueError(f"block {self.name!r}: role must be one of {LAYOUT_ROLES}, got {self.role!r}")

    def ranges(self) -> list[range]:
        return [
            range(self.first + k * self.stride, self.first + k * self.stride + self.size)
            for k in range(self.repeats)
        ]

    def __contains__(self, seed: int) -> bool:
        return any(seed in r for r in self.ranges())


DEMOS = SeedBlock(
    "demos", 0, 10_000, "the policies' demonstrations (task k from k * stride)", "train", 100_000, 5
)
CHECK = SeedBlock(
    "check", 10_000, 10_000, "the benchmark check's episodes (`env check`, the demo's check)", "tune"
)
POLICY_EVAL = SeedBlock(
    "policy_eval", 500_000, 100_000, "the policy's own success rates (`policy evaluate`)", "evaluate"
)
POLICY_TUNE = SeedBlock(
    "policy_tune",
    600_000,
    100_000,
    "choosing a policy's training settings (`policy eval --seed`; validation layouts on LIBERO)",
    "tune",
)
STRENGTHS = SeedBlock(
    "strengths", 800_000, 100_000, "perturbation strengths (benchmarks/perturbation_strengths)", "tune"
)
COLLECT = SeedBlock("collect", 1_000_000, 500_000, "collections (the quick and paper presets)", "train")
COLLECT_SMOKE = SeedBlock("collect_smoke", 1_500_000, 500_000, "the smoke demo's collection", "train")
COLLECT_EVAL = SeedBlock(
    "collect_eval", 3_000_000, 1_000_000, "the eval preset's collection (headline Phase 1)", "train"
)
TUNE = SeedBlock("tune", 5_000_000, 1_000_000, "closed-loop tuning of candidate shields", "tune")
EVALUATE = SeedBlock("evaluate", 6_000_000, 1_000_000, "closed-loop evaluation on held-out seeds", "evaluate")
COLLECT_SPEED = SeedBlock(
    "collect_speed", 7_000_000, 100_000, "collection speed (benchmarks/collect_speed)", "train"
)
COLLECT_VISION = SeedBlock("collect_vision", 7_100_000, 400_000, "the vision preset's collection", "train")
COLLECT_RECOVERY = SeedBlock(
    "collect_recovery",
    7_500_000,
    500_000,
    "the recovery collection (benchmarks/recovery_correction)",
    "train",
)
VIEW_PROBE = SeedBlock(
    "view_probe", 8_000_000, 1_000_000, "probes of the view rectifier's settings and the onset", "tune"
)
VIEW_FIT = SeedBlock(
    "view_fit", 9_000_000, 1_000_000, "the view rectifier's nominal reference images", "train"
)

BLOCKS: dict[str, SeedBlock] = {
    b.name: b
    for b in (
        DEMOS,
        CHECK,
        POLICY_EVAL,
        POLICY_TUNE,
        STRENGTHS,
        COLLECT,
        COLLECT_SMOKE,
        COLLECT_EVAL,
        TUNE,
        EVALUATE,
        COLLECT_SPEED,
        COLLECT_VISION,
        COLLECT_RECOVERY,
        VIEW_PROBE,
        VIEW_FIT,
    )
}


# (module doc) the closed loop's held-out samples of ``evaluate``, then the probes' samples of ``view_probe``
_E, _T = "evaluate", "tune"
SAMPLES: dict[str, SeedBlock] = {
    s.name: s
    for s in (
        SeedBlock("evaluate_main", 6_000_000, 100_000, "`vla-shield evaluate`'s default, always-on arms", _E),
        SeedBlock("evaluate_eval_run", 6_100_000, 100_000, "the eval preset's evaluation, value gate", _E),
        SeedBlock("site_shielding", 6_200_000, 100_000, "benchmarks/site_shielding", _E),
        SeedBlock("view_rectification", 6_300_000, 100_000, "the first view rectifier", _E),
        SeedBlock("view_rectification_blur", 6_400_000, 100_000, "the quick demo's shield", _E),
        SeedBlock("view_rectification_blur_interior", 6_500_000, 100_000, "the blur's sigma refit", _E),
        SeedBlock("view_rectification_intermittent", 6_600_000, 100_000, "blur that comes and goes", _E),
        SeedBlock("view_rectification_onset", 6_700_000, 100_000, "a blur from step 20", _E),
        SeedBlock("view_rectification_onset_families", 6_800_000, 100_000, "onset, every family", _E),
        SeedBlock("corruption_suite", 6_900_000, 50_000, "benchmarks/corruption_suite", _E),
        SeedBlock("view_probe_heldout", 6_950_000, 50_000, "view_probes --heldout", _E),
        SeedBlock("view_probe_fill", 8_000_000, 100_000, "the fill probe, the turn probe's images", _T),
        SeedBlock("view_probe_nsr", 8_100_000, 100_000, "the Wiener ratio probe", _T),
        SeedBlock("view_probe_blur_range", 8_200_000, 100_000, "the blur range probe's images", _T),
        SeedBlock("view_probe_onset_ratio", 8_500_200, 200, "the onset ratio probe's images", _T),
        SeedBlock("view_probe_onset_step", 8_500_400, 99_600, "the onset step probe", _T),
        SeedBlock("rectifier_probes", 8_600_000, 100_000, "benchmarks/rectifier_probes", _T),
    )
}


def misplaced_samples(
    samples: dict[str, SeedBlock] = SAMPLES, blocks: dict[str, SeedBlock] = BLOCKS
) -> list[str]:
    """Why a sample is misplaced: it overlaps another, or lies outside every block of its role (none in
    :data:`SAMPLES`: tested)."""
    found = [f"{a} overlaps {b}" for a, b in overlapping(samples)]
    for sample in samples.values():
        parent = block_of(sample.first, blocks)
        if parent is None or parent.role != sample.role or any(r[-1] not in parent for r in sample.ranges()):
            found.append(f"{sample.name} lies outside every {sample.role} block")
    return found


def overlapping(blocks: dict[str, SeedBlock] = BLOCKS) -> list[tuple[str, str]]:
    """Pairs of blocks that share a seed (none in :data:`BLOCKS`: tested)."""
    spans = sorted((r.start, r.stop, b.name) for b in blocks.values() for r in b.ranges())
    found, reach = [], None  # reach: (stop, name) of the span that reaches furthest so far
    for start, stop, name in spans:
        if reach is not None and start < reach[0]:
            found.append((reach[1], name))
        if reach is None or stop > reach[0]:
            reach = (stop, name)
    return found


def block_of(seed: int, blocks: dict[str, SeedBlock] = BLOCKS) -> SeedBlock | None:
    """The block that holds ``seed`` (blocks do not overlap), or None."""
    return next((b for b in blocks.values() if seed in b), None)


def layout_roles(n_layouts: int) -> dict[str, range]:
    """role -> the layouts of a pool of ``n_layouts`` its seeds reach (module doc; LIBERO's 50: train
    0-29, tune 30-39, evaluate 40-49)."""
    if n_layouts < len(LAYOUT_ROLES):
        raise ValueError(f"a pool of {n_layouts} layouts cannot give each of {LAYOUT_ROLES} its own")
    ends = np.round(np.cumsum(_LAYOUT_SHARES) * n_layouts).astype(int)
    starts = np.r_[0, ends[:-1]]
    return {role: range(int(a), int(b)) for role, a, b in zip(LAYOUT_ROLES, starts, ends)}


def layout_of(seed: int, n_layouts: int, blocks: dict[str, SeedBlock] = BLOCKS) -> int:
    """The layout (index into a pool of ``n_layouts``) that episode ``seed`` starts from: one of its
    block's role (a seed outside every block: ``train``), ``seed`` modulo that role's share."""
    block = block_of(int(seed), blocks)
    pool = layout_roles(n_layouts)["train" if block is None else block.role]
    return pool[int(seed) % len(pool)]


def evaluation_leaks(
    n_layouts: int, layout: Callable[[int, int], int] = layout_of, blocks: dict[str, SeedBlock] = BLOCKS
) -> list[tuple[str, int]]:
    """(block, layout) for every evaluation layout that a seed of a training or tuning block reaches
    under ``layout`` (none under :func:`layout_of`: tested). The seeds checked are each range's first
    ``n_layouts`` (``layout`` is taken to depend on the seed modulo at most that) and its last."""
    evaluation = set(layout_roles(n_layouts)["evaluate"])
    found = set()
    for block in blocks.values():
        if block.role != "evaluate":
            seeds = [s for r in block.ranges() for s in (*r[:n_layouts], r[-1])]
            found |= {(block.name, lay) for s in seeds if (lay := layout(s, n_layouts)) in evaluation}
    return sorted(found)
