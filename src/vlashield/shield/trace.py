"""One shielded control step, typed: the :class:`Mode` a shield is in and the :class:`StepRecord` that
``Shield.trace`` holds for every step (what took the action, the gate's events, the risk, the cost).

Every reader of a trace (the closed loop's pairing and rates, the branches, the benchmarks, the tests)
goes through these fields: ``record.acted`` says whether the shield, not the bare policy, took the
step's action; ``record.entered`` whether the gate entered recovery at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from vlashield.rectification.view import ViewStep
from vlashield.shield.gate import GateEvent

__all__ = ["Mode", "StepRecord"]


class Mode(str, Enum):
    """What the shield is doing, one value at a time (``Shield.mode``); set by ``reset``, ``_on_enter``,
    ``_on_exit`` and the fail-safe of ``select_action``. A step's record holds the mode its action was
    taken in."""

    BARE = "bare"  # the policy acts on its own, its sites read
    RECOVERY = "recovery"  # a remedy (residual, replan, resample) changes how the policy is asked
    RETRY = "retry"  # a back-off motion drives, then the policy tries again
    HANDOVER = "handover"  # the fallback controller drives to the end of the episode
    HALTED = "halted"  # holding still to the end of the episode (a safe stop; a fault when fail-closed)
    FAULTED = "faulted"  # a fault: the policy acts unshielded to the end of the episode (fail-open)


@dataclass
class StepRecord:
    """Shield step ``t``. Risk fields are None where no reading was taken (a halted or handed-over step)."""

    t: int
    mode: Mode = Mode.BARE  # what took this step's action
    actuators: tuple[str, ...] = ()  # the remedy's actuators (mode RECOVERY)
    events: list[GateEvent] = field(default_factory=list)  # the gate's events at this step, in order
    p: float | None = None  # calibrated risk p_t
    ttf: float | None = None  # predicted steps to failure
    policy_calls: int = 0  # chunk computations spent (N candidates count N)
    fault: str | None = None  # the exception's type, where the fail-safe caught one
    ms: float = 0.0  # wall time of the step
    policy_ms: float = 0.0  # of it, inside the policy's calls (its site hooks included)
    view: ViewStep = field(default_factory=ViewStep)  # what the view rectifier did
    domain: str | None = None  # the failure domain a routed shield's entry chose
    value_gain: float | None = None  # the value gate's predicted gain of its best actuator
    delta_norm: float | None = None  # ||Delta|| of the residual written
    candidates: list[float] | None = None  # the resampled candidates' risks
    chosen: int | None = None  # the candidate acted on

    def note(self, event: GateEvent) -> None:
        """Keep ``event`` if something happened."""
        if event.kind:
            self.events.append(event)

    @property
    def acted(self) -> bool:
        """Did the shield take this step's action (a remedy, retry, handover or halt), not the policy on
        its own (bare, or unshielded after a fault)?"""
        return self.mode not in (Mode.BARE, Mode.FAULTED)

    @property
    def entered(self) -> bool:
        """Did the gate enter recovery at this step?"""
        return any(e.kind == "enter" for e in self.events)

    @property
    def rectified(self) -> bool:
        return self.view.rectified
