"""Every block of episode seeds the project uses, named, so that no two jobs share an episode.

An episode's seed fixes its layout, instruction, perturbation realisation and the policy's chunk noise,
so a seed used to train, tune or choose something must never reappear where a result is measured. Each
job below takes its first seed from its block here (tested: no two blocks overlap, and no module writes
a seed of its own). A block is ``size`` seeds from ``first``; a block with ``repeats`` > 1 is that many
such runs, ``stride`` apart (demonstrations: one run per task). Fresh evaluation blocks of the benchmarks
(6,100,000+, 6,400,000+, ...) are sub-blocks of ``evaluate``.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    "POLICY_EVAL",
    "STRENGTHS",
    "TUNE",
    "VIEW_FIT",
    "VIEW_PROBE",
    "SeedBlock",
    "overlapping",
]


@dataclass(frozen=True)
class SeedBlock:
    """``repeats`` runs of ``size`` seeds, the k-th from ``first + k * stride``."""

    name: str
    first: int
    size: int
    what: str
    stride: int = 0
    repeats: int = 1

    def ranges(self) -> list[range]:
        return [
            range(self.first + k * self.stride, self.first + k * self.stride + self.size)
            for k in range(self.repeats)
        ]

    def __contains__(self, seed: int) -> bool:
        return any(seed in r for r in self.ranges())


DEMOS = SeedBlock("demos", 0, 10_000, "TinyVLA's demonstrations (task k from k * stride)", 100_000, 5)
CHECK = SeedBlock("check", 10_000, 10_000, "the benchmark check's episodes (`env check`, the demo's check)")
POLICY_EVAL = SeedBlock("policy_eval", 500_000, 100_000, "the policy's own success rates (`policy evaluate`)")
STRENGTHS = SeedBlock(
    "strengths", 800_000, 100_000, "perturbation strengths (benchmarks/perturbation_strengths)"
)
COLLECT = SeedBlock("collect", 1_000_000, 500_000, "collections (the quick and paper presets)")
COLLECT_SMOKE = SeedBlock("collect_smoke", 1_500_000, 500_000, "the smoke demo's collection")
COLLECT_EVAL = SeedBlock(
    "collect_eval", 3_000_000, 1_000_000, "the eval preset's collection (headline Phase 1)"
)
TUNE = SeedBlock("tune", 5_000_000, 1_000_000, "closed-loop tuning of candidate shields")
EVALUATE = SeedBlock("evaluate", 6_000_000, 1_000_000, "closed-loop evaluation on held-out seeds")
COLLECT_SPEED = SeedBlock("collect_speed", 7_000_000, 100_000, "collection speed (benchmarks/collect_speed)")
COLLECT_VISION = SeedBlock("collect_vision", 7_100_000, 400_000, "the vision preset's collection")
COLLECT_RECOVERY = SeedBlock(
    "collect_recovery", 7_500_000, 500_000, "the recovery collection (benchmarks/recovery_correction)"
)
VIEW_PROBE = SeedBlock(
    "view_probe", 8_000_000, 1_000_000, "probes of the view rectifier's settings and the onset"
)
VIEW_FIT = SeedBlock("view_fit", 9_000_000, 1_000_000, "the view rectifier's nominal reference images")

BLOCKS: dict[str, SeedBlock] = {
    b.name: b
    for b in (
        DEMOS,
        CHECK,
        POLICY_EVAL,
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
