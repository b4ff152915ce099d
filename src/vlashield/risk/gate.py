"""The hysteresis trigger gate (the paper's §3.5) and its open-loop threshold sweep (Figure 6).

The gate is a two-state machine over the calibrated risk p_t: it **enters** recovery mode at the first
step with p_t >= delta_high and **exits** after K consecutive steps with p_t < delta_low. The same
:class:`HysteresisGate` runs online inside the shield (one ``step`` per control step) and offline here
over stored risk traces.

Sweep metrics, per gate setting, over held-out episodes:

- per step: TPR = P(active | y = 1), FPR = P(active | y = 0), precision = P(y = 1 | active);
- per episode: an episode *alarms* if the gate ever enters; a failed episode is *detected* if it first
  alarms at or before its failure time t_f (a later alarm is too late to act on). ``episode_tpr`` =
  detected / failed episodes, ``episode_fpr`` = alarming successful episodes / successful episodes, each
  with its Wilson 95% interval; lead time = t_f - (first alarm step), in steps, over detected episodes.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlashield.risk.metrics import episode_detection
from vlashield.stats import wilson_interval

__all__ = [
    "DELTA_HIGH_GRID",
    "GateConfig",
    "HysteresisGate",
    "best_at_fpr",
    "bound_reachable",
    "gate_trace",
    "sweep_gate",
]

# Entry thresholds swept: 0.30 .. 0.90 in 0.05, then 0.91 .. 0.99 in 0.01. Calibrated risk piles up near
# 1 (a third of all steps fall in the top ECE bin), so that is where one more false alarm is decided.
DELTA_HIGH_GRID = tuple(round(0.3 + 0.05 * i, 2) for i in range(13)) + tuple(
    round(0.91 + 0.01 * i, 2) for i in range(9)
)


@dataclass(frozen=True)
class GateConfig:
    delta_high: float = 0.9  # enter when p_t >= delta_high
    delta_low: float = 0.55  # ... exit after exit_steps consecutive steps with p_t < delta_low
    exit_steps: int = 3  # K

    def validate(self) -> None:
        if not 0.0 <= self.delta_low <= self.delta_high <= 1.0:
            raise ValueError(
                f"need 0 <= delta_low <= delta_high <= 1, got {self.delta_low}, {self.delta_high}"
            )
        if self.exit_steps < 1:
            raise ValueError(f"exit_steps K must be >= 1, got {self.exit_steps}")


class HysteresisGate:
    """``step(p)`` -> whether recovery mode is active at this step; ``reset()`` between episodes."""

    def __init__(self, cfg: GateConfig):
        cfg.validate()
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.active = False
        self._below = 0

    def enter(self) -> None:
        """Enter recovery mode now (the shield's gate decides entry with its own mechanisms)."""
        self.active, self._below = True, 0

    def step(self, p: float) -> bool:
        if not np.isfinite(p):
            raise ValueError(f"risk must be a finite probability, got {p}")
        if not self.active:
            self.active = p >= self.cfg.delta_high
            self._below = 0
        elif p < self.cfg.delta_low:
            self._below += 1
            if self._below >= self.cfg.exit_steps:
                self.active, self._below = False, 0
        else:
            self._below = 0
        return self.active


def gate_trace(p: np.ndarray, cfg: GateConfig) -> np.ndarray:
    """Run a fresh gate over one episode's risk trace (T,) -> active (T,) bool."""
    gate = HysteresisGate(cfg)
    return np.array([gate.step(float(v)) for v in p], dtype=bool)


def _rate(num: float, den: float) -> float:
    return float(num / den) if den else float("nan")


def sweep_gate(
    p: np.ndarray,
    y: np.ndarray,
    episode_slices: Sequence[slice],
    failed: np.ndarray,
    t_f: np.ndarray,
    delta_high: Sequence[float] = DELTA_HIGH_GRID,
    delta_low: Sequence[float] = (0.2, 0.35, 0.5, 0.65, 0.8),
    exit_steps: Sequence[int] = (1, 3, 5),
) -> list[dict]:
    """Metrics of every valid (delta_high, delta_low, K) on stored traces (see module doc)."""
    rows = []
    for dh, dl, k in itertools.product(delta_high, delta_low, exit_steps):
        if dl > dh:
            continue
        cfg = GateConfig(dh, dl, k)
        active = np.zeros(len(p), dtype=bool)
        first_alarm = np.full(len(episode_slices), -1)
        for e, sl in enumerate(episode_slices):
            trace = gate_trace(p[sl], cfg)
            active[sl] = trace
            if trace.any():
                first_alarm[e] = int(np.argmax(trace))
        episodes = episode_detection(first_alarm, failed, t_f)
        pos, neg = y == 1, y == 0
        rows.append(
            {
                "delta_high": dh,
                "delta_low": dl,
                "exit_steps": k,
                "step_tpr": _rate((active & pos).sum(), pos.sum()),
                "step_fpr": _rate((active & neg).sum(), neg.sum()),
                "step_precision": _rate((active & pos).sum(), active.sum()),
                "episode_tpr": episodes["tpr"],
                "episode_fpr": episodes["fpr"],
                "episode_tpr_ci95": episodes["tpr_ci95"],
                "episode_fpr_ci95": episodes["fpr_ci95"],
                "median_lead_steps": episodes["lead_steps"],
            }
        )
    return rows


def best_at_fpr(
    rows: list[dict], max_fpr: float = 0.1, bound: bool = False, per_step: bool = False
) -> dict | None:
    """The setting with the best episode TPR (then longest lead) among those with episode FPR <= max_fpr,
    or, with ``bound``, among those whose FPR's Wilson 95% upper bound is <= max_fpr, or, with
    ``per_step``, among those whose per-step FPR is <= max_fpr."""

    def fpr(r: dict) -> float:
        if per_step:
            return r["step_fpr"]
        return r["episode_fpr_ci95"][1] if bound else r["episode_fpr"]

    ok = [r for r in rows if fpr(r) <= max_fpr and np.isfinite(r["episode_tpr"])]
    if not ok:
        return None
    return max(ok, key=lambda r: (r["episode_tpr"], np.nan_to_num(r["median_lead_steps"], nan=-1.0)))


def bound_reachable(n_successes: int, max_fpr: float) -> bool:
    """Whether ``n_successes`` episodes can bound the FPR: zero false alarms put the Wilson 95% upper
    bound at or below ``max_fpr`` (at 0.1 that takes >= 35 successes)."""
    return wilson_interval(0, n_successes)[1] <= max_fpr
