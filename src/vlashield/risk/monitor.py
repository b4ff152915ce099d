"""Streaming risk, the shield's monitor: the last W steps' site records -> calibrated p_t, z_t and TTF.

A *record* is what collection stores for a step: the pooled activations (D,) of every captured site, of
the chunk that produced that step's action (so a record repeats within a chunk), cast to the dataset's
activation dtype (float16 by default) and read back as float32. The window ending at step t is steps
t-W+1..t, edge-padded with the episode's first record, as :func:`vlashield.risk.data.window_indices`
pads them, so a monitor fed a stored episode step by step reproduces the batch predictions of
:func:`vlashield.risk.training.predict`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from vlashield.risk.model import RiskHead

__all__ = ["RiskMonitor", "RiskReading"]


@dataclass(frozen=True)
class RiskReading:
    step: int  # control step of the latest record
    p: float  # calibrated probability of failure within H steps
    logit: float
    ttf: float  # predicted steps to failure
    z: np.ndarray  # (z_dim,) float32 embedding


class RiskMonitor:
    """``reset()`` per episode, ``push(record, fresh)`` per control step -> :class:`RiskReading`.

    ``extra_sites`` are kept in the window too (the correction site, when it is not a head site).
    ``lookahead`` (the policy's n_action_steps): a record repeats until the next chunk, so when a fresh
    record arrives the readings of this step and the next ``lookahead - 1`` are computed in one batch
    and served while the record repeats (``fresh=False``); a fresh record earlier (a flushed queue)
    discards them. The readings are the ones step-by-step pushes would give (tested).
    """

    def __init__(
        self, head: RiskHead, extra_sites: Sequence[str] = (), dtype: str = "float16", lookahead: int = 1
    ):
        if lookahead < 1:
            raise ValueError(f"lookahead must be >= 1, got {lookahead}")
        self.head = head.eval()
        self.lookahead = lookahead
        self.window = head.config.window
        self.sites = list(dict.fromkeys([*head.site_names, *extra_sites]))
        self.dtype = np.dtype(dtype)
        self.reset()

    def reset(self) -> None:
        self._first: dict[str, np.ndarray] | None = None
        self._records: deque[dict[str, np.ndarray]] = deque(maxlen=self.window)
        self.step = -1
        self.reading: RiskReading | None = None
        self._ahead: list[RiskReading] = []

    def get_state(self) -> dict:
        """The monitor's episode state (records, step, latest reading), for branches restored later."""
        return {
            "first": self._first,
            "records": list(self._records),
            "step": self.step,
            "reading": self.reading,
            "ahead": list(self._ahead),
        }

    def set_state(self, state: dict) -> None:
        self._first, self.step, self.reading = state["first"], state["step"], state["reading"]
        self._records = deque(state["records"], maxlen=self.window)
        self._ahead = list(state["ahead"])

    def _as_stored(self, record: dict[str, np.ndarray], batch: bool = False) -> dict[str, np.ndarray]:
        out = {}
        for site in self.sites:
            if site not in record:
                raise ValueError(f"record lacks site {site!r}; the monitor reads {self.sites}")
            x = np.asarray(record[site], dtype=np.float32)
            want = 2 if batch else 1
            if x.ndim != want:
                raise ValueError(
                    f"site {site}: record must be {'(N, D)' if batch else '(D,)'}, got {x.shape}"
                )
            if not np.isfinite(x).all():
                raise ValueError(f"site {site}: activations hold NaN or inf")
            out[site] = x.astype(self.dtype).astype(np.float32)
        return out

    def history(self, site: str) -> np.ndarray:
        """The window ending at the latest record: (W, D) float32, edge-padded at the episode start."""
        if self._first is None:
            raise RuntimeError("no record pushed since reset")
        pad = [self._first[site]] * (self.window - len(self._records))
        return np.stack(pad + [r[site] for r in self._records])

    def _step_input(self, n: int, step: int) -> torch.Tensor | None:
        return torch.full((n,), step, dtype=torch.long) if self.head.config.time_input else None

    @torch.no_grad()
    def push(self, record: dict[str, np.ndarray], fresh: bool = True) -> RiskReading:
        """Add the record (site -> (D,)) of the next control step and read the risk there; ``fresh=False``
        says it is the previous step's record again (same chunk)."""
        if not fresh and self._ahead:
            self._records.append(self._records[-1])
            self.step += 1
            self.reading = self._ahead.pop(0)
            return self.reading
        stored = self._as_stored(record)
        if self._first is None:
            self._first = stored
        self._records.append(stored)
        self.step += 1
        n = self.lookahead if fresh else 1
        # step t + j's window: the last W rows of h and j repeats of its last (row i: h[min(i + j, W - 1)])
        rows = np.minimum(np.arange(self.window)[None] + np.arange(n)[:, None], self.window - 1)  # (n, W)
        windows = {site: torch.from_numpy(self.history(site)[rows]) for site in self.head.site_names}
        steps = torch.arange(self.step, self.step + n) if self.head.config.time_input else None
        out = self.head(windows, steps)
        logit = out["logit"].double().numpy()
        p = self.head.calibrated(logit)
        ttf = np.expm1(np.maximum(out["log_ttf"].double().numpy(), 0.0))
        readings = [
            RiskReading(
                self.step + j, float(p[j]), float(logit[j]), float(ttf[j]), out["z"][j].numpy().copy()
            )
            for j in range(n)
        ]
        self.reading, self._ahead = readings[0], readings[1:]
        return self.reading

    @torch.no_grad()
    def score(self, candidates: dict[str, np.ndarray]) -> np.ndarray:
        """Calibrated risk (N,) at the step about to be taken, for N candidate records (site -> (N, D)) of
        chunks computed there; nothing is pushed. Before the first record, each candidate is its own
        history (the edge padding of a first step)."""
        stored = self._as_stored(candidates, batch=True)
        n = len(next(iter(stored.values())))
        if self._first is None:
            windows = {
                s: torch.as_tensor(np.repeat(stored[s][:, None], self.window, axis=1))
                for s in self.head.site_names
            }
        else:  # the next step's window: this one without its oldest entry, then the candidate
            windows = {
                s: torch.as_tensor(
                    np.concatenate(
                        [np.repeat(self.history(s)[None, 1:], n, axis=0), stored[s][:, None]], axis=1
                    )
                )
                for s in self.head.site_names
            }
        logit = self.head(windows, self._step_input(n, self.step + 1))["logit"].double().numpy()
        return self.head.calibrated(logit)
