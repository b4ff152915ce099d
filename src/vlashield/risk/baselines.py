"""Baselines for the risk head, given the same inputs and the same tuning budget.

**Trivial scores** (what a figure must beat before it says anything about activations):

- ``clock``: the episode step itself. Successful episodes end early and failed ones run to the horizon,
  so the step alone separates the classes over all steps; the time-matched metrics give it ~0.5.
- ``context``: P(y = 1 | task, variant, step), a gradient-boosted model of the episode's task and
  perturbation variant and the step, fitted on the training split. It knows which conditions fail and
  when, and nothing about this episode.

**Learned detectors on activations** (SAFE, Gu et al. 2025, and a linear probe), each reading one site:

- ``safe_mlp`` scores each step alone, ``safe_lstm`` runs causally over the episode so far, on the
  deepest captured site (SAFE reads the VLA's last layer);
- ``linear_probe``: logistic regression on one step of the site whose probe scores best on validation.

Like for like with the risk head: the same horizon labels and the same per-step loss weights (post-failure
steps weighted as the head's ``post_failure_weight``), the episode step as an extra input when the head
reads it (``time_input``: the head's Fourier features of t / time_scale), the same weight averaging
(EMA) and checkpoint rule (lowest validation BCE), retrained at every seed, and a small grid of
hyperparameters chosen on validation by ``auc_time_matched`` (:func:`tune`), as the head's own variants
are. Every detector is scikit-learn-shaped: ``fit(train, val)`` then ``score(data)`` -> (N,) logits.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler
from torch import nn

from vlashield.fitting import BestState, fit_early_stopped
from vlashield.risk.data import StepData
from vlashield.risk.metrics import prefailure_mask, time_matched

__all__ = [
    "BASELINES",
    "BASELINE_GRIDS",
    "LEARNED",
    "ClockBaseline",
    "ContextBaseline",
    "LinearProbeDetector",
    "SafeConfig",
    "SafeDetector",
    "step_features",
    "tune",
]

# The baselines every Phase 1 run trains, and those of them that read activations.
BASELINES = ("clock", "context", "safe_mlp", "safe_lstm", "linear_probe")
LEARNED = ("safe_mlp", "safe_lstm", "linear_probe")


def step_features(step: np.ndarray, scale: float) -> np.ndarray:
    """(N,) steps -> (N, 9) float32: [u, sin(pi k u), cos(pi k u)] for k = 1..4, u = step / scale (the
    risk head's time features)."""
    u = (np.asarray(step, dtype=np.float32) / scale)[:, None]
    k = np.pi * np.arange(1, 5, dtype=np.float32)
    return np.concatenate([u, np.sin(u * k), np.cos(u * k)], axis=1)


def _time_scale(data: StepData) -> float:
    return float(max(int(e["length"]) for e in data.episodes))


class ClockBaseline:
    """Score = the episode step (no fitting)."""

    name = "clock"

    def fit(self, train: StepData, val: StepData) -> ClockBaseline:
        return self

    def score(self, data: StepData) -> np.ndarray:
        return data.step.astype(np.float64)


class ContextBaseline:
    """P(y | task, variant, step) by gradient boosting on the training split (module doc)."""

    name = "context"

    def __init__(self, seed: int = 0):
        self.seed = seed

    def _x(self, data: StepData) -> np.ndarray:
        task = np.array([self.tasks_.get(e["task"], -1) for e in data.episodes])[data.episode]
        variant = np.array([self.variants_.get(e["variant"], -1) for e in data.episodes])[data.episode]
        return np.stack([task, variant, data.step], axis=1).astype(np.float64)

    def fit(self, train: StepData, val: StepData) -> ContextBaseline:
        self.tasks_ = {t: i for i, t in enumerate(sorted({e["task"] for e in train.episodes}))}
        self.variants_ = {v: i for i, v in enumerate(sorted({e["variant"] for e in train.episodes}))}
        self.model_ = HistGradientBoostingClassifier(
            categorical_features=[0, 1], max_iter=200, learning_rate=0.1, random_state=self.seed
        ).fit(self._x(train), train.y)
        return self

    def score(self, data: StepData) -> np.ndarray:
        return self.model_.decision_function(self._x(data))


@dataclass
class SafeConfig:
    kind: str = "mlp"  # "mlp" (per step) or "lstm" (causal over the episode)
    site: str = ""  # the one site it reads
    hidden: int = 128
    lr: float = 1e-3
    time_input: bool = False  # also read the episode step (as the risk head does when it does)
    post_failure_weight: float = 0.0  # loss weight of steps after t_f (as the risk head)
    epochs: int = 40
    patience: int = 5  # epochs without a lower validation BCE before stopping
    ema_decay: float = 0.995  # per-batch moving average of the weights (as the risk head); 0: off
    episodes_per_batch: int = 8
    seed: int = 0

    def validate(self) -> None:
        if self.kind not in ("mlp", "lstm"):
            raise ValueError(f"kind must be 'mlp' or 'lstm', got {self.kind!r}")
        if not self.site:
            raise ValueError("SafeConfig.site is empty: name the site the detector reads")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")


class _MLP(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Dropout(0.1), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, D) -> (B, T)
        return self.net(x)[..., 0]


class _LSTM(nn.Module):
    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.lstm = nn.LSTM(width, hidden, batch_first=True)
        self.out = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.lstm(x)[0])[..., 0]


class SafeDetector:
    """SAFE-style MLP or LSTM on one site (module doc): ``fit(train, val)``, ``score(data)``."""

    def __init__(self, cfg: SafeConfig):
        cfg.validate()
        self.cfg = cfg
        self.name = f"safe_{cfg.kind}"
        self.model_: nn.Module | None = None

    def _features(self, data: StepData) -> np.ndarray:
        if self.cfg.site not in data.acts:
            raise ValueError(f"SAFE baseline reads site {self.cfg.site!r}; data holds {list(data.acts)}")
        x = (data.acts[self.cfg.site] - self.mean_) / self.std_
        if self.cfg.time_input:
            x = np.concatenate([x, step_features(data.step, self.time_scale_)], axis=1)
        return x.astype(np.float32)

    def _sequences(self, data: StepData) -> list[tuple[torch.Tensor, ...]]:
        x, w = self._features(data), data.loss_weights(self.cfg.post_failure_weight)
        y = data.y.astype(np.float32)
        return [
            (torch.from_numpy(x[sl]), torch.from_numpy(y[sl]), torch.from_numpy(w[sl]))
            for sl in data.episode_slices()
        ]

    @staticmethod
    def _loss(model: nn.Module, batch) -> torch.Tensor:
        x, y, w = (nn.utils.rnn.pad_sequence([b[i] for b in batch], batch_first=True) for i in range(3))
        loss = F.binary_cross_entropy_with_logits(model(x), y, reduction="none")
        return (loss * w).sum() / w.sum().clamp_min(1e-9)  # padding has weight 0

    def fit(self, train: StepData, val: StepData) -> SafeDetector:
        cfg = self.cfg
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        if cfg.site not in train.acts:
            raise ValueError(f"SAFE baseline reads site {cfg.site!r}; data holds {list(train.acts)}")
        acts = train.acts[cfg.site]
        self.mean_, self.std_ = acts.mean(0), np.maximum(acts.std(0), 1e-4)
        self.time_scale_ = _time_scale(train)
        tr, va = self._sequences(train), self._sequences(val)
        model = (_MLP if cfg.kind == "mlp" else _LSTM)(tr[0][0].shape[1], cfg.hidden)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
        averaged = None
        if cfg.ema_decay:
            ema_fn = torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay)
            averaged = torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=ema_fn)
        judged = model if averaged is None else averaged.module

        def train_epoch(epoch: int) -> None:
            model.train()
            order = rng.permutation(len(tr))
            for a in range(0, len(order), cfg.episodes_per_batch):
                loss = self._loss(model, [tr[i] for i in order[a : a + cfg.episodes_per_batch]])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if averaged is not None:
                    averaged.update_parameters(model)

        def val_bce(epoch: int) -> float:
            judged.eval()
            with torch.no_grad():
                return float(self._loss(judged, va))

        best = BestState(judged)
        fit_early_stopped(train_epoch, val_bce, best.keep, max_epochs=cfg.epochs, patience=cfg.patience)
        best.restore()
        self.model_ = judged.eval()
        return self

    @torch.no_grad()
    def score(self, data: StepData) -> np.ndarray:
        """Per-step failure logits, (N,), in ``data``'s step order."""
        if self.model_ is None:
            raise RuntimeError("SafeDetector is not fitted")
        return np.concatenate([self.model_(x[None])[0].numpy() for x, _, _ in self._sequences(data)])


class LinearProbeDetector:
    """Logistic regression on one step of one site, standardised; ``C`` the inverse L2 strength."""

    name = "linear_probe"

    def __init__(self, site: str, C: float = 0.1, time_input: bool = False, post_failure_weight: float = 0.0):
        self.site, self.C, self.time_input, self.post_failure_weight = (
            site,
            C,
            time_input,
            post_failure_weight,
        )

    def _x(self, data: StepData) -> np.ndarray:
        if self.site not in data.acts:
            raise ValueError(f"linear probe reads site {self.site!r}; data holds {list(data.acts)}")
        x = data.acts[self.site]
        return (
            np.concatenate([x, step_features(data.step, self.time_scale_)], axis=1) if self.time_input else x
        )

    def fit(self, train: StepData, val: StepData) -> LinearProbeDetector:
        self.time_scale_ = _time_scale(train)
        x = self._x(train)
        self.scaler_ = StandardScaler().fit(x)
        weights = train.loss_weights(self.post_failure_weight)
        self.model_ = LogisticRegression(C=self.C, max_iter=500).fit(
            self.scaler_.transform(x), train.y, sample_weight=weights
        )
        return self

    def score(self, data: StepData) -> np.ndarray:
        return self.model_.decision_function(self.scaler_.transform(self._x(data)))


# The tuning budget of each learned baseline: the grid its setting is chosen from on validation.
BASELINE_GRIDS: dict[str, list[dict[str, Any]]] = {
    "safe_mlp": [{"hidden": h, "lr": lr} for h in (64, 128) for lr in (1e-3, 3e-3)],
    "safe_lstm": [{"hidden": h, "lr": lr} for h in (64, 128) for lr in (1e-3, 3e-3)],
    "linear_probe": [{"C": c} for c in (0.01, 0.1, 1.0)],
}


def val_auc_time_matched(score: np.ndarray, val: StepData) -> float:
    """``auc_time_matched`` of ``score`` (N,) on ``val``'s pre-failure steps (metrics module doc)."""
    keep = prefailure_mask(val.step, val.per_step("t_f"))
    return time_matched(score[keep], val.y[keep], val.step[keep], with_ap=False)["auc"]


def tune(
    make: Callable[..., Any], grid: Sequence[dict[str, Any]], train: StepData, val: StepData
) -> tuple[Any, list[dict[str, Any]]]:
    """Fit ``make(**setting)`` for every setting, keep the one with the best validation
    ``auc_time_matched``; returns (fitted detector, [{setting, val_auc_time_matched}])."""
    best, best_value, table = None, -np.inf, []
    for setting in grid:
        detector = make(**setting).fit(train, val)
        value = val_auc_time_matched(detector.score(val), val)
        table.append({"setting": setting, "val_auc_time_matched": value})
        if np.isfinite(value) and value > best_value:
            best, best_value = detector, value
    if best is None:
        raise ValueError("no setting gave a finite validation auc_time_matched (val needs both classes)")
    return best, table


def safe_factory(kind: str, site: str, **shared: Any) -> Callable[..., SafeDetector]:
    """``make(**setting)`` for :func:`tune`: a SafeDetector of ``kind`` on ``site``."""
    base = SafeConfig(kind=kind, site=site, **shared)
    return lambda **setting: SafeDetector(dataclasses.replace(base, **setting))
