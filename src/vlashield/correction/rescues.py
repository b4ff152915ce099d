"""Rescue and harm at branch points, one summary for both rescue tests (Phase 2's flows,
:mod:`vlashield.correction.rescue`; the corrections learned from recoveries,
:mod:`vlashield.recovery.rescue`).

A row is one branch point: ``episode`` (its id), the row fields named in ``keys``, and per arm whether
the branch succeeded. Rescue = successes among the points of failed episodes, harm = failures among
the points of successful ones (Wilson 95%). Arms are compared on the failing points by exact McNemar
twice: by point, and by episode (a sign test over the episodes where one arm rescued more of the
episode's points than the other), since the points of one episode share its state and are not
independent; the by-episode test is the one to quote.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from vlashield.stats import PairedOutcomes, wilson_interval

__all__ = ["arm_mcnemar", "rate_entry", "rescue_summary"]


def rate_entry(hits: int, n: int) -> dict[str, Any]:
    return {
        "rate": hits / n if n else float("nan"),
        "ci95": list(wilson_interval(hits, n)),
        "hits": hits,
        "n": n,
    }


def _arm_rates(failed: list[dict], kept: list[dict], arm: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """One arm's rescue among the ``failed`` rows, its harm among the ``kept`` ones (none for the expert,
    which only takes over failing states) and its rescue by each of ``keys`` (row fields)."""
    entry = {"rescue": rate_entry(sum(bool(r[arm]) for r in failed), len(failed))}
    if arm != "expert":
        entry["harm"] = rate_entry(sum(not r[arm] for r in kept), len(kept))
    for key in keys:
        entry[f"rescue_by_{key}"] = {
            g: rate_entry(sum(bool(r[arm]) for r in failed if r[key] == g), sum(r[key] == g for r in failed))
            for g in sorted({r[key] for r in failed})
        }
    return entry


def arm_mcnemar(failed: list[dict], a: str, b: str) -> dict[str, Any]:
    """Arm ``a`` against arm ``b`` on the ``failed`` rows: points only ``a`` / only ``b`` rescues and the
    exact McNemar p, and under ``episodes`` the same counted by episode (module doc)."""
    by_point = PairedOutcomes.of((bool(r[b]), bool(r[a])) for r in failed)
    rescued: dict[Any, list[int]] = defaultdict(lambda: [0, 0])  # episode -> [a's rescues, b's]
    for r in failed:
        rescued[r["episode"]][0] += bool(r[a])
        rescued[r["episode"]][1] += bool(r[b])
    by_episode = PairedOutcomes.of((nb > na, na > nb) for na, nb in rescued.values())
    return {"a_only": by_point.rescues, "b_only": by_point.harms, "p": by_point.p_value(),
            "episodes": {"a_more": by_episode.rescues, "b_more": by_episode.harms, "n": len(rescued),
                         "p": by_episode.p_value()}}  # fmt: skip


def rescue_summary(
    failed: list[dict], kept: list[dict], arms: tuple[str, ...], keys: tuple[str, ...], controls=()
) -> dict[str, Any]:
    """Per arm (and the expert) its rescue, harm and rescue by each of ``keys``; under ``mcnemar``, each
    arm that is not one of ``controls`` against every other arm (:func:`arm_mcnemar`, ``"a vs b"``)."""
    out: dict[str, Any] = {arm: _arm_rates(failed, kept, arm, keys) for arm in (*arms, "expert")}
    out["mcnemar"] = {
        f"{a} vs {b}": arm_mcnemar(failed, a, b) for a in arms if a not in controls for b in arms if b != a
    }
    return out
