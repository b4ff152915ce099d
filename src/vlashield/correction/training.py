"""Training the residual flow and its controls (the paper's Table 4) on the corrector's training states.

The states are the steps heading into failure (the corrector's ``failure`` class: y = 1, t <= t_f) of the
training split, for failure types with a conceptor; validation states likewise, for early stopping and
the reported figures. Per state: a = U_k coordinates of the site's activation, its failure type f, and

- ``conceptor`` (the method): target M_f a - a (``targets.py``), condition [z_t, task one-hot, failure-type
  posterior], z_t the Phase 1 head's embedding (standardised on train), the posterior a multinomial
  logistic regression on z_t fitted on the training states;
- ``gaussian`` control: the same condition, target a random direction (seeded, uniform on the sphere)
  with the conceptor target's norm: same magnitudes, no direction;
- ``own_encoder`` control: the conceptor target, conditioned on [e(window), task one-hot] instead, e a
  linear encoder of the site's last W standardised activations trained jointly with the flow.

Early stopping on the validation CFM loss (fixed seeded tau and noise). Reported per role on validation:
``val_loss``; ``residual_norm``, the mean norm of U_k f (activation units) of one seeded sample per state
after the bound (``max_norm``: the 95th percentile of the training conceptor targets' lifted norms unless
set); ``mean_residual_norm``, the norm of the average of 8 samples per state (the part of the correction
that does not depend on the noise); ``nonzero_frac``, the share of states whose bounded residual norm is
above a tenth of the median conceptor-target norm; ``direction_cosine``, the mean cosine between the
sample and the conceptor target.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from torch import nn

from vlashield.config import config_from_dict, load_artifact, save_artifact
from vlashield.correction.classes import class_masks
from vlashield.correction.corrector import Corrector
from vlashield.correction.modeling_correction import ResidualFlow
from vlashield.correction.targets import conceptor_targets, target_maps
from vlashield.fitting import BestState, fit_early_stopped
from vlashield.risk.data import StepData, window_indices
from vlashield.rollout.labels import FAILURE_TYPES

__all__ = [
    "ROLES",
    "Conditioner",
    "FlowConfig",
    "FlowStates",
    "flow_states",
    "load_flow",
    "save_flow",
    "train_flow",
]

ROLES = ("conceptor", "gaussian", "own_encoder")


@dataclass
class FlowConfig:
    role: str = "conceptor"  # conceptor | gaussian | own_encoder (module doc)
    # The velocity net
    hidden: int = 256
    layers: int = 3
    noise_scale: float = 1.0  # x_0 = noise_scale * eps; 0 = one deterministic correction per condition
    # Sampling
    sample_steps: int = 10
    method: str = "euler"  # euler | midpoint
    max_norm: float | None = None  # bound on |U_k f| (activation units); None = 95th pct of train targets
    potent_only: bool = False  # keep only the part of U_k f in the site's potent space (vla-shield potent)
    # Optimisation
    batch_size: int = 256
    lr: float = 1e-3
    max_epochs: int = 60
    patience: int = 6
    seed: int = 0

    def validate(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.method not in ("euler", "midpoint"):
            raise ValueError(f"method must be 'euler' or 'midpoint', got {self.method!r}")
        if self.max_norm is not None and not self.max_norm > 0:
            raise ValueError(f"max_norm must be > 0 or None, got {self.max_norm}")


@dataclass
class FlowStates:
    """One split's training states: a (N, k), f names (N,), conceptor targets (N, k), z (N, z_dim),
    task one-hot (N, T), windows of the site (N, W, D) standardised."""

    a: np.ndarray
    failure_type: np.ndarray
    target: np.ndarray
    z: np.ndarray
    task: np.ndarray
    window: np.ndarray


def flow_states(
    data: StepData, z: np.ndarray, corrector: Corrector, tasks: list[str], window: int, site_std: np.ndarray
) -> FlowStates:
    """The states heading into failure of ``data`` with their conceptor targets (module doc); windows
    standardised with the subspace mean and ``site_std`` (D,), the training split's spread."""
    types = [f for f in FAILURE_TYPES if f"type.{f}" in corrector.conceptors]
    names = np.asarray(FAILURE_TYPES)[data.failure_type]
    rows = np.flatnonzero(class_masks(data)["failure"] & np.isin(names, types))
    if len(rows) == 0:
        raise ValueError("no steps heading into a failure type with a conceptor: nothing to train on")
    h = data.acts[corrector.site]
    a = corrector.subspace.project(h[rows])
    target = conceptor_targets(a, names[rows], target_maps(corrector.conceptors, types))
    task_of = data.per_step("task")[rows]
    task = (task_of[:, None] == np.asarray(tasks)[None]).astype(np.float32)
    windows = (h[window_indices(rows, data.starts, window)] - corrector.subspace.mean_) / site_std
    return FlowStates(a, names[rows], target, z[rows], task, windows.astype(np.float32))


class Conditioner(nn.Module):
    z_mean: torch.Tensor  # buffers: the standardisation of z
    z_std: torch.Tensor
    """cond for a role: [standardised z, task, softmax(posterior(z))] or [encoder(window), task]."""

    def __init__(self, role: str, z_dim: int, n_types: int, window_shape: tuple[int, int]):
        super().__init__()
        self.role = role
        self.register_buffer("z_mean", torch.zeros(z_dim))
        self.register_buffer("z_std", torch.ones(z_dim))
        if role == "own_encoder":
            self.encoder = nn.Sequential(
                nn.Flatten(), nn.Linear(int(np.prod(window_shape)), z_dim), nn.Tanh()
            )
        else:
            self.posterior = nn.Linear(z_dim, n_types).requires_grad_(False)

    def fit_posterior(self, z: np.ndarray, failure_type: np.ndarray) -> None:
        """z standardisation and the multinomial logistic regression of failure type on z (train)."""
        mean, std = z.mean(0), np.maximum(z.std(0), 1e-4)
        self.z_mean.copy_(torch.as_tensor(mean))
        self.z_std.copy_(torch.as_tensor(std))
        if self.role != "own_encoder" and self.posterior.out_features == 1:
            self.posterior.weight.zero_()  # one failure type: its posterior is 1 everywhere
            self.posterior.bias.zero_()
        elif self.role != "own_encoder":
            fit = LogisticRegression(max_iter=2000).fit((z - mean) / std, failure_type)
            if len(fit.classes_) != self.posterior.out_features:
                raise ValueError(
                    f"{len(fit.classes_)} failure types in the data, {self.posterior.out_features} expected"
                )
            with torch.no_grad():
                coef, bias = fit.coef_, fit.intercept_
                if len(fit.classes_) == 2:  # scikit-learn's binary form: one logit for the second class
                    coef, bias = np.vstack([-coef / 2, coef / 2]), np.r_[-bias / 2, bias / 2]
                self.posterior.weight.copy_(torch.as_tensor(coef))
                self.posterior.bias.copy_(torch.as_tensor(bias))

    def forward(self, z: torch.Tensor, task: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        if self.role == "own_encoder":
            return torch.cat([self.encoder(window), task], dim=1)
        zs = (z - self.z_mean) / self.z_std
        return torch.cat([zs, task, torch.softmax(self.posterior(zs), dim=1)], dim=1)


def cond_dim(conditioner: Conditioner, states: FlowStates) -> int:
    one = [torch.as_tensor(v[:1], dtype=torch.float32) for v in (states.z, states.task, states.window)]
    return conditioner(*one).shape[1]


def _tensors(s: FlowStates, rows: np.ndarray, x1: np.ndarray) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(v[rows], dtype=torch.float32) for v in (x1, s.z, s.task, s.window))


def _gaussian_like(target: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=target.shape)
    return d / np.linalg.norm(d, axis=1, keepdims=True) * np.linalg.norm(target, axis=1, keepdims=True)


def train_flow(
    cfg: FlowConfig,
    train: FlowStates,
    val: FlowStates,
    corrector: Corrector,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[Conditioner, ResidualFlow, dict[str, Any], np.ndarray]:
    """Fit one role's flow (and conditioner); returns them with its validation figures (module doc) and
    the bounded residual norms of its validation states (N,)."""
    cfg.validate()
    torch.manual_seed(cfg.seed)
    started = time.time()
    lifted_norm = np.linalg.norm(corrector.subspace.lift(train.target), axis=1)
    max_norm = cfg.max_norm or float(np.quantile(lifted_norm, 0.95))
    x1_train = _gaussian_like(train.target, cfg.seed) if cfg.role == "gaussian" else train.target
    x1_val = _gaussian_like(val.target, cfg.seed + 1) if cfg.role == "gaussian" else val.target
    types = sorted(set(train.failure_type))
    conditioner = Conditioner(cfg.role, train.z.shape[1], len(types), train.window.shape[1:])
    conditioner.fit_posterior(train.z, train.failure_type)
    flow = ResidualFlow(
        train.a.shape[1], cond_dim(conditioner, train), cfg.hidden, cfg.layers, cfg.noise_scale
    )
    params = [p for p in [*flow.parameters(), *conditioner.parameters()] if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    val_batch = _tensors(val, np.arange(len(val.a)), x1_val)

    def val_loss() -> float:
        with torch.no_grad():
            gen = torch.Generator().manual_seed(cfg.seed + 7)
            return float(flow.loss(val_batch[0], conditioner(*val_batch[1:]), gen))

    def train_epoch(epoch: int) -> None:
        flow.train()
        order = rng.permutation(len(train.a))
        for i in range(0, len(order), cfg.batch_size):
            x1, z, task, window = _tensors(train, order[i : i + cfg.batch_size], x1_train)
            loss = flow.loss(x1, conditioner(z, task, window))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        flow.eval()

    best = BestState(flow, conditioner)
    stopped = fit_early_stopped(
        train_epoch,
        lambda epoch: val_loss(),
        best.keep,
        max_epochs=cfg.max_epochs,
        patience=cfg.patience,
        progress=progress,
    )
    best.restore()
    figures, norms = _figures(cfg, flow, conditioner, val, corrector, max_norm)
    figures |= {
        "val_loss": stopped.best_score,
        "best_epoch": stopped.best_epoch,
        "max_norm": max_norm,
        "seconds": round(time.time() - started, 1),
    }
    return conditioner, flow, figures, norms


@torch.no_grad()
def _figures(
    cfg, flow, conditioner, val: FlowStates, corrector: Corrector, max_norm
) -> tuple[dict, np.ndarray]:
    cond = conditioner(*[torch.as_tensor(v, dtype=torch.float32) for v in (val.z, val.task, val.window)])
    draws = [
        flow.sample(cond, torch.Generator().manual_seed(cfg.seed + i), cfg.sample_steps, cfg.method)
        .double()
        .numpy()
        for i in range(8)
    ]
    lifted = [corrector.residual(d, max_norm, cfg.potent_only) for d in draws]
    norms = np.linalg.norm(lifted[0], axis=1)
    target = corrector.subspace.lift(val.target)
    target_norm = np.linalg.norm(target, axis=1)
    cosine = np.sum(lifted[0] * target, axis=1) / np.maximum(norms * target_norm, 1e-12)
    figures = {
        "residual_norm": float(norms.mean()),
        "mean_residual_norm": float(np.linalg.norm(np.mean(lifted, axis=0), axis=1).mean()),
        "target_norm": float(np.median(target_norm)),
        "nonzero_frac": float(np.mean(norms > 0.1 * np.median(target_norm))),
        "direction_cosine": float(cosine.mean()),
        "val_states": len(val.a),
    }
    return figures, norms


def save_flow(folder: Path, conditioner: Conditioner, flow: ResidualFlow, meta: dict[str, Any]) -> None:
    """``folder/flow_<role>.safetensors`` (``flow.*``, ``cond.*``) and ``.json`` (config, dims, figures)."""
    tensors = {f"flow.{k}": v for k, v in flow.state_dict().items()}
    tensors |= {f"cond.{k}": v for k, v in conditioner.state_dict().items()}
    save_artifact(folder, f"flow_{conditioner.role}", tensors, meta)


def load_flow(folder: Path, role: str) -> tuple[Conditioner, ResidualFlow, dict[str, Any]]:
    """The role's flow and conditioner from ``folder``; errors name a missing or mismatched file."""
    tensors, meta = load_artifact(folder, f"flow_{role}", f"{role} flow")
    try:
        cfg = config_from_dict(FlowConfig, meta["config"])
        dims = meta["dims"]
        conditioner = Conditioner(role, dims["z_dim"], dims["n_types"], tuple(dims["window"]))
        flow = ResidualFlow(dims["k"], dims["cond_dim"], cfg.hidden, cfg.layers, cfg.noise_scale)
        conditioner.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("cond.")})
        flow.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("flow.")})
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{folder / f'flow_{role}.json'} does not match its weights ({err})") from err
    return conditioner.eval(), flow.eval(), meta
