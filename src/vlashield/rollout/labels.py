"""Failure events, episode outcomes and per-step labels (the paper's §3.2, Table 1).

Episode outcome. A successful episode has no failure. A failed episode (no success within the horizon)
gets the first rule that applies, in this order:

1. ``drop``: the object was lifted while held (z > z0 + ``lift_height`` with both pads touching) and
   later lost contact and fell back (z < z0 + ``drop_height``). t_f = the first step without contact.
2. ``collision``: a robot geom pressed on the table, walls or a task fixture with a normal force above
   ``collision_force`` newtons. t_f = the first such step.
3. Otherwise the episode timed out, and the type says how far it got:
   ``grasp_misalignment`` (never touched the object), ``grasp_imprecision`` (touched it but never
   engaged it: for liftable objects, never held it with both pads; otherwise never kept contact for
   ``engage_steps`` consecutive steps), ``stall`` (engaged the object but did not finish).
   t_f for timeouts is the **point of no return** (``timeout_rule="counterfactual"``): the first step t
   from which a reference controller (the scripted expert), restored into the saved simulator state
   before step t and run without perturbation, can no longer succeed within the remaining horizon.
   Found by bisection, assuming recoverability only gets lost over time. The cheaper fallback
   (``timeout_rule="stall"``, also used where no snapshots or reference exist) is the **stall onset**:
   the first step at which the episode's best shaped reward so far is within ``stall_tolerance`` of the
   best it ever reaches, i.e. the start of the final plateau of task progress.

Per-step labels for a failed episode with failure time t_f: y_t = 1[t_f - t <= H] and TTF_t = max(t_f - t, 0)
(steps). Successful episodes have y_t = 0 and TTF_t = NaN (masked). Behavioural class: ``success``
(succeeded, never perturbed), ``recovery`` (perturbed at some step, then succeeded), ``failure``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from vlashield.rollout.episode import Trajectory

__all__ = [
    "BEHAVIOURS",
    "FAILURE_TYPES",
    "EpisodeOutcome",
    "FailureType",
    "LabelConfig",
    "classify_episode",
    "detect_collision",
    "detect_drop",
    "point_of_no_return",
    "stall_onset",
    "step_labels",
]


class FailureType(str, Enum):
    NONE = "none"
    DROP = "drop"
    COLLISION = "collision"
    GRASP_MISALIGNMENT = "grasp_misalignment"
    GRASP_IMPRECISION = "grasp_imprecision"
    STALL = "stall"


FAILURE_TYPES: tuple[str, ...] = tuple(f.value for f in FailureType)  # index = integer code in datasets
BEHAVIOURS: tuple[str, ...] = ("success", "recovery", "failure")


@dataclass
class LabelConfig:
    """Thresholds of the failure rules (metres, newtons, steps)."""

    horizon: int = 30  # H: y_t = 1 when failure is at most H steps away
    lift_height: float = 0.03  # object counts as lifted this far above its start height
    drop_height: float = 0.01  # ... and as dropped when back below this height above its start
    collision_force: float = 300.0  # normal force on table/walls/fixtures that counts as a collision
    engage_steps: int = 5  # consecutive contact steps that count as engaging a non-liftable object
    timeout_rule: str = "counterfactual"  # or "stall"
    stall_tolerance: float = 0.25  # shaped-reward units (0-10 scale) for the stall-onset fallback

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon H must be >= 1 step, got {self.horizon}")
        if self.timeout_rule not in ("counterfactual", "stall"):
            raise ValueError(f"timeout_rule must be 'counterfactual' or 'stall', got {self.timeout_rule!r}")
        if not 0 <= self.drop_height < self.lift_height:
            raise ValueError("need 0 <= drop_height < lift_height")


@dataclass
class EpisodeOutcome:
    success: bool
    failure_type: FailureType
    t_f: int | None  # failure time in steps (None for successes)
    t_f_rule: str  # "none", "event", "counterfactual" or "stall"
    behaviour: str  # one of BEHAVIOURS


def detect_drop(traj: Trajectory, cfg: LabelConfig) -> int | None:
    """First step without contact before a lifted, held object fell back down; None if never."""
    z = traj.signal("object_pos")[:, 2] - traj.signal("object_pos")[0, 2] if traj.length else np.zeros(0)
    contact = traj.signal("object_contact")
    lifted_held = (z > cfg.lift_height) & traj.signal("object_grasped")
    if not lifted_held.any():
        return None
    after_lift = np.arange(len(z)) > np.argmax(lifted_held)
    fallen = np.flatnonzero(after_lift & ~contact & (z < cfg.drop_height))
    if not len(fallen):
        return None
    touching = np.flatnonzero(contact[: fallen[0]])
    return int(touching[-1] + 1)


def detect_collision(traj: Trajectory, cfg: LabelConfig) -> int | None:
    """First step with a robot-vs-fixture normal force above ``collision_force``; None if never."""
    hits = np.flatnonzero(traj.signal("fixture_force") > cfg.collision_force)
    return int(hits[0]) if len(hits) else None


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


def _timeout_type(traj: Trajectory, cfg: LabelConfig, liftable: bool) -> FailureType:
    contact = traj.signal("object_contact")
    if not contact.any():
        return FailureType.GRASP_MISALIGNMENT
    if liftable:
        engaged = bool(traj.signal("object_grasped").any())
    else:
        engaged = _longest_run(contact) >= cfg.engage_steps
    return FailureType.STALL if engaged else FailureType.GRASP_IMPRECISION


def stall_onset(traj: Trajectory, cfg: LabelConfig) -> int:
    """First step whose running-best shaped reward is within ``stall_tolerance`` of the episode's best."""
    best_so_far = np.maximum.accumulate(traj.signal("reward"))
    return int(np.argmax(best_so_far >= best_so_far[-1] - cfg.stall_tolerance))


def point_of_no_return(length: int, recoverable: Callable[[int], bool]) -> int:
    """Smallest t in [0, length] with ``recoverable(t)`` False, by bisection (t = length never is)."""
    lo, hi = 0, length  # invariant: every t < lo is recoverable, hi is not
    while lo < hi:
        mid = (lo + hi) // 2
        if recoverable(mid):
            lo = mid + 1
        else:
            hi = mid
    return lo


def classify_episode(
    traj: Trajectory,
    cfg: LabelConfig,
    *,
    liftable: bool,
    recoverable: Callable[[int], bool] | None = None,
) -> EpisodeOutcome:
    """Outcome of one episode. ``recoverable(t)`` runs the counterfactual replay from before step t."""
    perturbed = bool(traj.perturbed.any())
    if traj.success:
        return EpisodeOutcome(True, FailureType.NONE, None, "none", "recovery" if perturbed else "success")
    drop = detect_drop(traj, cfg) if liftable else None
    if drop is not None:
        return EpisodeOutcome(False, FailureType.DROP, drop, "event", "failure")
    collision = detect_collision(traj, cfg)
    if collision is not None:
        return EpisodeOutcome(False, FailureType.COLLISION, collision, "event", "failure")
    kind = _timeout_type(traj, cfg, liftable)
    if cfg.timeout_rule == "counterfactual" and recoverable is not None:
        return EpisodeOutcome(
            False, kind, point_of_no_return(traj.length, recoverable), "counterfactual", "failure"
        )
    return EpisodeOutcome(False, kind, stall_onset(traj, cfg), "stall", "failure")


def step_labels(outcome: EpisodeOutcome, length: int, horizon: int) -> dict[str, np.ndarray]:
    """Per-step labels: ``y`` (T,) int8, ``ttf`` (T,) float32 (NaN = masked), ``failure_type`` and
    ``behaviour`` (T,) int8 codes into FAILURE_TYPES and BEHAVIOURS."""
    t = np.arange(length)
    if outcome.t_f is None:
        y = np.zeros(length, dtype=np.int8)
        ttf = np.full(length, np.nan, dtype=np.float32)
    else:
        y = (outcome.t_f - t <= horizon).astype(np.int8)
        ttf = np.maximum(outcome.t_f - t, 0).astype(np.float32)
    return {
        "y": y,
        "ttf": ttf,
        "failure_type": np.full(length, FAILURE_TYPES.index(outcome.failure_type.value), dtype=np.int8),
        "behaviour": np.full(length, BEHAVIOURS.index(outcome.behaviour), dtype=np.int8),
    }
