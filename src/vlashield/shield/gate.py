"""The shield's gate: the hysteresis state machine and the paper's Table 5 mechanisms, each switchable.

``ShieldGate.step(...)`` runs once per control step, after the step's risk p_t is read, and decides whether
recovery mode is active for the *next* step. Without any mechanism switched on it is exactly
:class:`vlashield.risk.gate.HysteresisGate` (enter at p_t >= delta_high, exit after K consecutive steps
with p_t < delta_low; tested). The mechanisms (all off by default):

============================  ==========================================================================
``nominal_floor``             nominal-aware threshold: enter only at p_t >= max(delta_high, floor); the
                              floor is a high quantile of the risk of nominal successful validation
                              episodes (:func:`nominal_floor`), so a clean rollout seldom crosses it
``persistence`` (M)           trigger persistence: enter only after M consecutive steps at the threshold
``budget``                    recovery budget: leave after this many active steps
``cooldown``                  no entry for this many steps after an exit
``min_action_change``         temporal action gate: enter only if ||a_t - a_{t-1}|| of the base policy's
                              actions is at least this (the base action is changing)
``min_candidate_change``      candidate action gate: enter only if the corrected chunk differs from the
                              base chunk (max abs over the chunk, same noise) by at least this
``task_delta_high``           task-conditioned entry thresholds (task -> delta_high)
``stall_steps``               adaptive stall exit: leave if, after this many active steps, p_t has not
                              fallen below its value at entry minus ``stall_margin``
``always_on``                 the always-on baselines: active at every step, nothing else applies
============================  ==========================================================================

Every step returns a :class:`GateEvent` naming what happened (``kind``: ``enter``, ``exit``, ``blocked``,
or ``""``) and why (``reason``: an exit's ``low``, ``budget``, ``stall``; a block's ``cooldown``,
``persistence``, ``action``, ``candidate``; a forced entry's ``forced`` or ``value:<actuator>``), which the
shield traces (written ``kind:reason``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from vlashield.risk.gate import GateConfig, HysteresisGate

__all__ = ["ForcedGate", "GateEvent", "ShieldGate", "ShieldGateConfig", "nominal_floor"]


@dataclass
class ShieldGateConfig:
    delta_high: float = 0.9
    delta_low: float = 0.55
    exit_steps: int = 3  # K
    always_on: bool = False
    nominal_floor: float = 0.0
    persistence: int = 1
    budget: int = 0  # 0: no limit
    cooldown: int = 0
    min_action_change: float = 0.0
    min_candidate_change: float = 0.0
    task_delta_high: dict[str, float] = field(default_factory=dict)
    stall_steps: int = 0  # 0: off
    stall_margin: float = 0.0

    def validate(self) -> None:
        self.hysteresis().validate()
        for name in ("persistence", "budget", "cooldown", "stall_steps"):
            if getattr(self, name) < (1 if name == "persistence" else 0):
                raise ValueError(f"gate {name} must be >= {1 if name == 'persistence' else 0}")
        for task, value in self.task_delta_high.items():
            if not self.delta_low <= value <= 1.0:
                raise ValueError(f"task_delta_high[{task!r}] = {value} must lie in [delta_low, 1]")

    def hysteresis(self) -> GateConfig:
        return GateConfig(self.delta_high, self.delta_low, self.exit_steps)

    def entry_threshold(self, task: str | None) -> float:
        high = self.delta_high if task is None else self.task_delta_high.get(task, self.delta_high)
        return max(high, self.nominal_floor)


@dataclass(frozen=True)
class GateEvent:
    active: bool  # recovery mode for the next step
    kind: str = ""  # what changed (module doc): enter | exit | blocked | "" (nothing)
    reason: str = ""  # why (module doc)

    def __str__(self) -> str:
        return f"{self.kind}:{self.reason}" if self.reason else self.kind


class ShieldGate:
    def __init__(self, cfg: ShieldGateConfig):
        cfg.validate()
        self.cfg = cfg
        self._hysteresis = HysteresisGate(cfg.hysteresis())
        self.reset()

    def reset(self) -> None:
        self._hysteresis.reset()
        self._high = 0  # consecutive steps at or above the entry threshold
        self._since_exit: int | None = None
        self._active_steps = 0
        self._entry_p = 1.0

    @property
    def active(self) -> bool:
        return self.cfg.always_on or self._hysteresis.active

    def release(self, why: str) -> GateEvent:
        """Leave recovery mode from outside (an actuator finished its work); the cooldown starts."""
        self._hysteresis.reset()
        self._since_exit, self._active_steps = 0, 0
        return GateEvent(False, "exit", why)

    def step(
        self,
        p: float,
        task: str | None = None,
        action_change: float = float("inf"),
        candidate_change: Callable[[], float] | None = None,
    ) -> GateEvent:
        """Update with step t's risk ``p``; ``action_change`` = ||a_t - a_{t-1}|| of the base actions and
        ``candidate_change()`` (called only when an entry hinges on it) the corrected-vs-base chunk gap."""
        if not np.isfinite(p):
            raise ValueError(f"risk must be a finite probability, got {p}")
        cfg = self.cfg
        if cfg.always_on:
            return GateEvent(True)
        if self._hysteresis.active:
            return self._while_active(p)
        if self._since_exit is not None:
            self._since_exit += 1
        self._high = self._high + 1 if p >= cfg.entry_threshold(task) else 0
        if self._high == 0:
            return GateEvent(False)
        if self._since_exit is not None and self._since_exit <= cfg.cooldown:
            return GateEvent(False, "blocked", "cooldown")
        if self._high < cfg.persistence:
            return GateEvent(False, "blocked", "persistence")
        if action_change < cfg.min_action_change:
            return GateEvent(False, "blocked", "action")
        if cfg.min_candidate_change > 0 and candidate_change is not None:
            if candidate_change() < cfg.min_candidate_change:
                return GateEvent(False, "blocked", "candidate")
        self._hysteresis.enter()
        self._active_steps, self._entry_p, self._high = 0, p, 0
        return GateEvent(True, "enter")

    def _while_active(self, p: float) -> GateEvent:
        cfg = self.cfg
        self._active_steps += 1
        if not self._hysteresis.step(p):
            return self.release("low")
        if cfg.budget and self._active_steps >= cfg.budget:
            return self.release("budget")
        if cfg.stall_steps and self._active_steps >= cfg.stall_steps and p > self._entry_p - cfg.stall_margin:
            return self.release("stall")
        return GateEvent(True)


class ForcedGate:
    """The gate of counterfactual branches (:mod:`vlashield.evaluation.branches`): it never enters by
    itself; :meth:`engage` makes recovery mode active from the next step on, for ``steps`` steps (None: to
    the end of the episode), whatever the risk. Same interface as :class:`ShieldGate`."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._left: int | None = 0  # active steps left; None: active to the end

    @property
    def active(self) -> bool:
        return self._left is None or self._left > 0

    def engage(self, steps: int | None, why: str = "forced") -> GateEvent:
        if steps is not None and steps < 1:
            raise ValueError(f"an engagement lasts >= 1 step, got {steps}")
        self._left = steps
        return GateEvent(True, "enter", why)

    def release(self, why: str) -> GateEvent:
        self._left = 0
        return GateEvent(False, "exit", why)

    def step(self, p: float, *_: object, **__: object) -> GateEvent:
        if not np.isfinite(p):
            raise ValueError(f"risk must be a finite probability, got {p}")
        if self._left is None or self._left == 0:
            return GateEvent(self.active)
        self._left -= 1
        return self.release("budget") if self._left == 0 else GateEvent(True)


def nominal_floor(max_risk: Sequence[float], quantile: float = 0.9) -> float:
    """The nominal-aware entry floor: the ``quantile`` of the per-episode maximum risk of nominal
    successful (validation) episodes, ``max_risk`` (E,)."""
    values = np.asarray(max_risk, dtype=np.float64)
    if len(values) == 0:
        raise ValueError("no nominal successful episodes to set the floor from")
    return float(np.quantile(values, quantile))
