"""SAFE-style failure detectors (Gu et al. 2025) on the same data: last-layer features, MLP or LSTM.

Both read one site only, the deepest captured one (SAFE reads the VLA's last layer), standardised with
training statistics, and are trained with BCE against the same horizon labels y_t as the risk head, so
that the comparison isolates what the risk head adds: several layers, a temporal window and its extra
objectives. The MLP scores each step alone; the LSTM runs causally over the episode so far. Scores are
turned into alarms by a :class:`~vlashield.risk.conformal.FunctionalConformalBand` calibrated on
successful validation rollouts, as SAFE does.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlashield.risk.data import StepData

__all__ = ["SafeDetector"]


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
    """``fit(train, val)`` then ``score(data)`` -> per-step logits (N,). ``kind`` is "mlp" or "lstm"."""

    def __init__(
        self,
        kind: str,
        site: str,
        hidden: int = 128,
        epochs: int = 40,
        patience: int = 5,
        lr: float = 1e-3,
        episodes_per_batch: int = 8,
        seed: int = 0,
    ):
        if kind not in ("mlp", "lstm"):
            raise ValueError(f"kind must be 'mlp' or 'lstm', got {kind!r}")
        self.kind, self.site, self.hidden = kind, site, hidden
        self.epochs, self.patience, self.lr, self.episodes_per_batch, self.seed = (
            epochs,
            patience,
            lr,
            episodes_per_batch,
            seed,
        )
        self.model_: nn.Module | None = None

    def _features(self, data: StepData) -> np.ndarray:
        if self.site not in data.acts:
            raise ValueError(f"SAFE baseline reads site {self.site!r}; data holds {list(data.acts)}")
        return data.acts[self.site]

    def _sequences(self, data: StepData) -> list[tuple[torch.Tensor, torch.Tensor]]:
        x = (self._features(data) - self.mean_) / self.std_
        return [
            (torch.from_numpy(x[sl]), torch.from_numpy(data.y[sl].astype(np.float32)))
            for sl in data.episode_slices()
        ]

    def _loss(self, model: nn.Module, batch) -> torch.Tensor:
        x = nn.utils.rnn.pad_sequence([b[0] for b in batch], batch_first=True)
        y = nn.utils.rnn.pad_sequence([b[1] for b in batch], batch_first=True)
        mask = nn.utils.rnn.pad_sequence([torch.ones(len(b[1])) for b in batch], batch_first=True)
        loss = F.binary_cross_entropy_with_logits(model(x), y, reduction="none")
        return (loss * mask).sum() / mask.sum()

    def fit(self, train: StepData, val: StepData) -> SafeDetector:
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        acts = self._features(train)
        self.mean_, self.std_ = acts.mean(0), np.maximum(acts.std(0), 1e-4)
        width = acts.shape[1]
        model = (_MLP if self.kind == "mlp" else _LSTM)(width, self.hidden)
        opt = torch.optim.AdamW(model.parameters(), lr=self.lr, weight_decay=1e-4)
        tr, va = self._sequences(train), self._sequences(val)
        best, best_state, since = float("inf"), None, 0
        for _ in range(self.epochs):
            model.train()
            order = rng.permutation(len(tr))
            for a in range(0, len(order), self.episodes_per_batch):
                loss = self._loss(model, [tr[i] for i in order[a : a + self.episodes_per_batch]])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            model.eval()
            with torch.no_grad():
                val_loss = float(self._loss(model, va))
            if val_loss < best:
                best, since = val_loss, 0
                best_state = {k: v.clone() for k, v in model.state_dict().items()}
            else:
                since += 1
                if since >= self.patience:
                    break
        model.load_state_dict(best_state)
        self.model_ = model.eval()
        return self

    @torch.no_grad()
    def score(self, data: StepData) -> np.ndarray:
        """Per-step failure logits, (N,), in ``data``'s step order."""
        if self.model_ is None:
            raise RuntimeError("SafeDetector is not fitted")
        return np.concatenate([self.model_(x[None])[0].numpy() for x, _ in self._sequences(data)])
